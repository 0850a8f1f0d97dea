"""Training: settings, the epochs rule, the weighted loss, learning a known function with either
network, seeding, LADDER_PORTABLE, and the paper's fast path equal to the portable one.

Most tests use small networks so they run in seconds on the shared CPU, on one torch thread
(tiny networks run faster on one, and far faster on a busy machine): the keypoint network at
8 channels, the paper's network narrowed to 2 conv channels and 16 hidden (stride 1 where the
fast path is tested: it folds any stride-1 conv the same way as the paper's). The fast path's
tests skip where it is unavailable (the `fast_path` fixture); tests on the paper's full network
are marked slow.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from backend.learning import fastpath, preprocess
from backend.learning.dataset import LabelledDataset
from backend.learning.policy import KeypointPolicy, PaperArchitecture, Policy, build_policy
from backend.learning.training import (
    HOLD_TOLERANCE,
    LossWeights,
    TrainingConfig,
    hindsight_turns,
    mean_loss,
    predict,
    random_shift,
    surrogate_loss,
    train,
)
from backend.sim.limits import JOINT_LIMITS, STEP_BOUNDS

SMALL = PaperArchitecture(conv_channels=2, hidden=16)  # stride 1: the fast path runs it
STRIDED = PaperArchitecture(conv_channels=2, hidden=16, stride=4)  # cheap on the portable path
KEYPOINT = {"channels": 8, "keypoints": 4, "hidden": 16, "pool": 4}


def square_problem(
    n: int, seed: int, *, state_term: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames with a bright 40-px square; the label is a known affine function of its position
    (rotation from x, extension from y) and, with state_term, the turntable's control is
    0.8 sin(table angle) of the robot's state. Returns frames, physical controls, states."""
    rng = np.random.default_rng(seed)
    frames = np.full((n, 250, 250, 3), 40, np.uint8)
    pos = rng.integers(0, 211, (n, 2))
    for f, (y, x) in zip(frames, pos, strict=True):
        f[y : y + 40, x : x + 40] = 255
    u = (pos - 105) / 105 * 0.9
    lo, hi = JOINT_LIMITS[:3, 0], JOINT_LIMITS[:3, 1]
    states = np.column_stack([rng.uniform(lo, hi, (n, 3)), rng.uniform(-np.pi, np.pi, n)])
    controls = np.zeros((n, 4))
    controls[:, 0], controls[:, 1] = u[:, 1], u[:, 0]
    if state_term:
        controls[:, 3] = 0.8 * np.sin(states[:, 3])
    return frames, controls * STEP_BOUNDS, states


def dataset(n: int = 48, seed: int = 0, *, state_term: bool = False) -> LabelledDataset:
    frames, controls, states = square_problem(n, seed, state_term=state_term)
    ds = LabelledDataset()
    ds.add(frames, controls, states=states, tier="analytical")
    return ds


def paper_policy(seed: int = 0, architecture: PaperArchitecture = SMALL) -> Policy:
    torch.manual_seed(seed)
    return build_policy(architecture)


def keypoint_policy(seed: int = 0, **settings) -> KeypointPolicy:
    torch.manual_seed(seed)
    return build_policy("keypoint", **{**KEYPOINT, **settings})


def _copy(policy: Policy) -> Policy:
    twin = build_policy(policy.architecture)
    twin.load_state_dict(policy.state_dict())
    return twin


def _same_weights(a: Policy, b: Policy) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


# -- settings ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"iterations": 0}, "iterations"),
        ({"iterations": 2.5}, "iterations"),
        ({"batch_size": 0}, "batch_size"),
        ({"min_iterations": 0}, "min_iterations"),
        ({"min_iterations": 10, "max_iterations": 5}, r"max_iterations \(5\) must be >="),
        ({"epochs": 0}, "epochs"),
        ({"epochs": float("inf")}, "epochs"),
        ({"optimizer": "rmsprop"}, "unknown optimizer 'rmsprop'"),
        ({"lr": 0}, "lr"),
        ({"lr": -1e-3}, "lr"),
        ({"lr": float("nan")}, "lr"),
        ({"momentum": 1.0}, "momentum"),
        ({"weight_decay": -1}, "weight_decay"),
        ({"rotation_weight": -1}, "rotation_weight"),
        ({"hold_weight": float("nan")}, "hold_weight"),
        ({"path": "gpu"}, "unknown training path 'gpu'"),
        ({"loss": "huber"}, "unknown loss 'huber'; expected one of l2, l1"),
        ({"path": "reference"}, "expected one of fast, portable"),
    ],
)
def test_bad_settings_are_refused(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        TrainingConfig(**kwargs)


def test_defaults_are_adam_and_the_epochs_rule() -> None:
    cfg = TrainingConfig()
    assert cfg.iterations is None
    assert (cfg.optimizer, cfg.learning_rate, cfg.batch_size) == ("adam", 1e-3, 64)
    assert (cfg.rotation_weight, cfg.hold_weight, cfg.path) == (1.0, 0.3, "fast")  # the search's
    assert TrainingConfig(optimizer="sgd").learning_rate == 0.003
    assert TrainingConfig(lr=0.5).learning_rate == 0.5


def test_iterations_grow_with_the_dataset_within_their_bounds() -> None:
    cfg = TrainingConfig(epochs=30, batch_size=64, min_iterations=200, max_iterations=1500)
    assert cfg.iterations_for(1) == 200  # a tiny dataset still trains the minimum
    assert cfg.iterations_for(100) == 200  # ceil(30 * 100 / 64) = 47 < 200
    assert cfg.iterations_for(2000) == 938  # ceil(30 * 2000 / 64) = 938: 30 epochs
    assert cfg.iterations_for(3200) == 1500  # exactly the maximum
    assert cfg.iterations_for(8000) == 1500  # a DAgger round's 8,000 frames: capped
    assert TrainingConfig(epochs=2.5, batch_size=4, min_iterations=1).iterations_for(10) == 7
    explicit = TrainingConfig(iterations=7, min_iterations=100)
    assert [explicit.iterations_for(n) for n in (1, 10_000)] == [7, 7]
    # train() takes as many steps as the rule says
    ds = dataset(10)
    cfg = TrainingConfig(epochs=2, batch_size=4, min_iterations=1, max_iterations=100)
    assert (
        len(train(keypoint_policy(), ds, TrainingConfig(**{**vars(cfg), "progress": False}))) == 5
    )


def test_training_on_an_empty_dataset_is_refused() -> None:
    with pytest.raises(ValueError, match="empty dataset"):
        train(keypoint_policy(), LabelledDataset(), TrainingConfig(iterations=1, progress=False))


# -- learning ------------------------------------------------------------------------------


def test_a_keypoint_network_fits_a_task_of_the_image_and_the_state() -> None:
    """Rotation and extension follow the square's position, the turntable the state's angle:
    the network must read both (a network that ignored either could not get near zero)."""
    ds = dataset(64, state_term=True)
    policy = keypoint_policy()
    before = mean_loss(policy, ds)
    assert before > 0.5  # a new policy holds still; the labels are far from zero
    cfg = TrainingConfig(iterations=60, batch_size=16, lr=0.01, progress=False)
    losses = train(policy, ds, cfg)
    assert np.mean(losses[-10:]) < 0.2 * np.mean(losses[:5])
    after = mean_loss(policy, ds)
    assert after < 0.1 * before
    frames, controls, states = square_problem(32, seed=1, state_term=True)
    assert mean_loss(policy, frames, controls, states) < 0.15 * before  # it generalises
    # each part of the label is learned: what the image says and what the state says
    labels = controls / STEP_BOUNDS
    err = ((predict(policy, frames, states) - labels) ** 2).mean(0)
    var = labels.var(0)
    for c in (0, 1, 3):
        assert err[c] < 0.2 * var[c], (c, err, var)


@pytest.mark.parametrize("path", ["portable", "fast"])
def test_the_papers_network_learns_a_known_function(path: str, request) -> None:
    if path == "fast":
        request.getfixturevalue("fast_path")
    # stride 4 keeps the portable path cheap; the fast path needs stride 1
    policy = paper_policy(architecture=STRIDED if path == "portable" else SMALL)
    assert fastpath.supports(policy) == (path == "fast")
    ds = dataset()
    before = mean_loss(policy, ds)
    cfg = TrainingConfig(
        iterations=40, batch_size=16, optimizer="sgd", lr=0.01, path=path, progress=False
    )
    losses = train(policy, ds, cfg)
    assert len(losses) == 40
    after = mean_loss(policy, ds)
    assert after < 0.3 * before
    # and it generalises to fresh frames of the same function
    frames, controls, _ = square_problem(24, seed=1)
    assert mean_loss(policy, frames, controls) < 0.5 * before


def test_same_seed_same_result_and_another_seed_differs() -> None:
    ds = dataset(24)
    runs = []
    for seed in (3, 3, 4):
        policy = keypoint_policy()
        cfg = TrainingConfig(iterations=4, batch_size=8, seed=seed, progress=False)
        runs.append((train(policy, ds, cfg), policy))
    (l1, p1), (l2, p2), (l3, _) = runs
    assert l1 == l2
    assert _same_weights(p1, p2)
    assert l1 != l3


# -- the weighted loss ---------------------------------------------------------------------


def _moving_and_hold(n_moving: int = 6, n_hold: int = 4, seed: int = 0):
    """Square-problem rows whose labels move, then rows whose labels hold still in rotation,
    extension and turntable (the gripper may still close: that is still 'hold')."""
    frames, controls, states = square_problem(n_moving + n_hold, seed, state_term=True)
    controls[:n_moving, 1] = np.maximum(np.abs(controls[:n_moving, 1]), 0.2 * STEP_BOUNDS[1])
    controls[n_moving:] = 0.0
    controls[n_moving:, 2] = -STEP_BOUNDS[2]
    return frames, controls, states


def _dataset_of(frames, controls, states) -> LabelledDataset:
    ds = LabelledDataset()
    ds.add(frames, controls, states=states, tier="sim_expert")
    return ds


@pytest.mark.parametrize("network", ["keypoint", "paper-fast"])
def test_the_weighted_loss_is_as_documented(network: str, request) -> None:
    """loss = sum_i w_i sum_c a_c (p_ic - y_ic)^2 / sum_i w_i, with a = (rotation_weight, 1, 1,
    1) and w_i = hold_weight for hold frames, 1 otherwise; both 1 is the paper's loss."""
    if network == "paper-fast":
        request.getfixturevalue("fast_path")
    ds = _dataset_of(*_moving_and_hold())
    hold = np.abs(ds.controls[:, (0, 1, 3)]).max(1) < HOLD_TOLERANCE
    assert hold.tolist() == [False] * 6 + [True] * 4
    make = keypoint_policy if network == "keypoint" else paper_policy
    tolerance = 1e-5 if network == "keypoint" else 0.03  # bf16 products on the fast path
    out = predict(make(), ds).astype(np.float64)
    errors = {"l2": (out - ds.controls) ** 2, "l1": np.abs(out - ds.controls)}
    settings = ((1.0, 1.0, "l2"), (3.0, 0.25, "l2"), (0.0, 0.0, "l2"), (1.0, 5.0, "l2"))
    for rotation_weight, hold_weight, kind in (*settings, (3.0, 0.25, "l1")):
        cfg = TrainingConfig(
            iterations=1,
            batch_size=len(ds),  # one batch of every row: the first loss is the whole set's
            rotation_weight=rotation_weight,
            hold_weight=hold_weight,
            loss=kind,
            progress=False,
        )
        (loss,) = train(make(), ds, cfg)  # the loss of a step is taken before its update
        w = np.where(hold, hold_weight, 1.0)
        a = np.array([rotation_weight, 1.0, 1.0, 1.0])
        expected = float((w * (errors[kind] * a).sum(1)).sum() / w.sum())
        assert loss == pytest.approx(expected, rel=tolerance), (rotation_weight, hold_weight, kind)
    unweighted = TrainingConfig(iterations=1, batch_size=len(ds), hold_weight=1.0, progress=False)
    (loss,) = train(make(), ds, unweighted)
    assert loss == pytest.approx(mean_loss(make(), ds), rel=tolerance)


@pytest.mark.parametrize("kind", ["l2", "l1"])
def test_the_fast_paths_loss_gradient_is_the_losss_derivative(kind: str) -> None:
    ds = _dataset_of(*_moving_and_hold())
    labels = torch.from_numpy(ds.controls)
    weights = LossWeights(labels, TrainingConfig(rotation_weight=3.0, loss=kind))
    idx = np.arange(len(ds))
    out = labels + 0.3 * torch.randn(labels.shape, generator=torch.Generator().manual_seed(0))
    out.requires_grad_(True)
    weights.loss(out, labels, idx).backward()
    assert torch.allclose(weights.grad(out.detach(), labels, idx), out.grad, atol=1e-6)


def _train_full_batch(ds: LabelledDataset, **weights) -> KeypointPolicy:
    policy = keypoint_policy(seed=5)
    cfg = TrainingConfig(iterations=3, batch_size=len(ds), lr=0.01, progress=False, **weights)
    train(policy, ds, cfg)
    return policy


def test_hold_weight_0_ignores_the_hold_frames() -> None:
    frames, controls, states = _moving_and_hold()
    other_frames, _, other_states = square_problem(len(frames), seed=9, state_term=True)
    swapped = frames.copy(), states.copy()
    swapped[0][6:], swapped[1][6:] = other_frames[6:], other_states[6:]  # other hold frames
    a, b = _dataset_of(frames, controls, states), _dataset_of(swapped[0], controls, swapped[1])
    assert _same_weights(
        _train_full_batch(a, hold_weight=0.0), _train_full_batch(b, hold_weight=0.0)
    )
    # the hold frames count otherwise (so the check above can fail)
    assert not _same_weights(_train_full_batch(a), _train_full_batch(b))
    # a dataset of hold frames only, weighted 0, trains to nothing and does not diverge
    only_hold = a.subset(np.arange(len(a)) >= 6)
    policy = keypoint_policy(seed=5)
    losses = train(policy, only_hold, TrainingConfig(iterations=2, hold_weight=0.0, progress=False))
    assert losses == [0.0, 0.0]
    assert _same_weights(policy, keypoint_policy(seed=5))


def test_rotation_weight_0_ignores_the_rotation_labels() -> None:
    frames, controls, states = _moving_and_hold()
    turned = controls.copy()
    turned[:6, 0] = -controls[:6, 0] + 0.1 * STEP_BOUNDS[0]
    a, b = _dataset_of(frames, controls, states), _dataset_of(frames, turned, states)
    zero = {"rotation_weight": 0.0}
    assert _same_weights(_train_full_batch(a, **zero), _train_full_batch(b, **zero))
    assert not _same_weights(_train_full_batch(a), _train_full_batch(b))


# -- the paths: portable everywhere, fast where available ----------------------------------


def test_ladder_portable_forces_the_portable_path_and_training_still_works(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("LADDER_PORTABLE", "1")
    assert fastpath.portable_forced()
    assert not fastpath.available()
    ds = dataset(16)
    fast, portable = paper_policy(), paper_policy()  # stride 1: the fast path's kind of net
    assert not fastpath.supports(fast)
    cfg = {"iterations": 3, "batch_size": 8, "optimizer": "sgd", "lr": 0.01, "progress": False}
    lf = train(fast, ds, TrainingConfig(**cfg, path="fast"))
    lp = train(portable, ds, TrainingConfig(**cfg, path="portable"))
    assert lf == lp and all(np.isfinite(lf))  # "fast" ran the portable path: the same steps
    assert _same_weights(fast, portable)
    assert not _same_weights(fast, paper_policy())
    x = preprocess.unpack_to_tensor(ds.packed)
    with torch.no_grad():
        np.testing.assert_array_equal(predict(fast, ds), fast(x).numpy())
    # the keypoint network trains as ever
    losses = train(keypoint_policy(), ds, TrainingConfig(iterations=3, progress=False))
    assert len(losses) == 3 and all(np.isfinite(losses))


@pytest.mark.usefixtures("fast_path")
def test_fast_and_portable_paths_follow_the_same_trajectory() -> None:
    ds = dataset(32)
    # SGD, whose steps are proportional to the gradients: Adam divides each by its own size, so a
    # near-zero gradient that bf16 rounds to the other sign moves that weight a whole step the other
    # way (fc1 weights 0.005 apart after 4 Adam steps of 0.001, on an AMX machine).
    cfg = {"iterations": 4, "batch_size": 16, "progress": False, "optimizer": "sgd"}
    fast, ref = paper_policy(), paper_policy()
    assert fastpath.supports(fast)
    lf = train(fast, ds, TrainingConfig(**cfg, path="fast"))
    lr = train(ref, ds, TrainingConfig(**cfg, path="portable"))
    assert lf != lr  # two computations (bf16 and float32) ...
    np.testing.assert_allclose(lf, lr, rtol=0.03, atol=1e-3)  # ... of the same steps
    for (name, a), b in zip(fast.state_dict().items(), ref.state_dict().values(), strict=True):
        assert (a - b).abs().max() <= 0.05 * b.abs().max() + 1e-4, name


def _reference_and_fast_gradients(policy: Policy, frames: np.ndarray, labels: torch.Tensor):
    x = preprocess.frames_to_tensor(frames)
    loss = surrogate_loss(policy(x), labels)
    policy.zero_grad(set_to_none=True)
    loss.backward()
    ref = {k: v.grad.clone() for k, v in policy.named_parameters()}
    policy.zero_grad(set_to_none=True)
    net = fastpath.FastNet(policy, own_fc1=True)
    with torch.no_grad():
        out = net.forward(x.permute(0, 2, 3, 1), keep=True)
        net.backward((out - labels) * (2.0 / len(labels)))
    fast = {k: v.grad for k, v in policy.named_parameters() if v.grad is not None}
    fast["fc1.weight"] = net.layout.feature_unpermutation(net.fc1_weight.grad)
    return ref, fast


@pytest.mark.usefixtures("fast_path")
@pytest.mark.parametrize(
    "architecture",
    [
        SMALL,
        PaperArchitecture(conv_channels=3, kernel=8, hidden=8),  # folded by 3, input padded
        PaperArchitecture(conv_channels=2, kernel=10, hidden=8),  # 241 is prime: no fold
    ],
    ids=["11x11-fold-2", "8x8-fold-3-padded", "10x10-unfolded"],
)
def test_fast_gradients_equal_autograd_of_the_portable_network(architecture) -> None:
    frames, controls, _ = square_problem(6, seed=2)
    labels = torch.from_numpy(controls / STEP_BOUNDS).float()
    policy = paper_policy(architecture=architecture)
    ref, fast = _reference_and_fast_gradients(policy, frames, labels)
    assert ref.keys() == fast.keys()
    layout = fastpath.SpaceToDepth.for_architecture(architecture)
    assert layout.r * layout.out_side == architecture.conv_out
    for name, r in ref.items():
        f = fast[name].double()
        r = r.double()
        cosine = float((f * r).sum() / (f.norm() * r.norm()))
        assert cosine > 0.999, name
        assert (f - r).abs().max() <= 0.05 * r.abs().max(), name


def test_fold_of_packed_frames_equals_fold_of_unpacked_frames() -> None:
    frames, _, _ = square_problem(3, seed=4)
    binary = preprocess.binarise(frames)
    layout = fastpath.SpaceToDepth.for_architecture(PaperArchitecture())
    assert (layout.r, layout.taps, layout.in_side, layout.out_side) == (2, 6, 125, 120)
    a = layout.fold_input(torch.from_numpy(binary))
    b = layout.fold_packed(preprocess.pack_frames(binary))
    assert a.dtype == b.dtype == torch.bfloat16
    assert torch.equal(a, b)


@pytest.mark.usefixtures("fast_path")
def test_fast_training_writes_fc1_back_into_the_module() -> None:
    ds = dataset(16)
    policy = paper_policy()
    before = policy.fc1.weight.detach().clone()
    train(policy, ds, TrainingConfig(iterations=2, batch_size=8, progress=False))
    assert not torch.equal(before, policy.fc1.weight)
    x = preprocess.unpack_to_tensor(ds.packed)
    with torch.no_grad():
        ref = policy(x)
    fast = torch.from_numpy(predict(policy, ds))
    assert (fast - ref).abs().max() < 0.02


def test_on_iteration_and_progress_bar(capsys) -> None:
    ds = dataset(8)
    seen: list[tuple[int, float]] = []
    losses = train(
        keypoint_policy(),
        ds,
        TrainingConfig(iterations=3, batch_size=4, progress=True),
        on_iteration=lambda i, loss: seen.append((i, loss)),
    )
    assert seen == list(enumerate(losses))
    err = capsys.readouterr().err
    assert "train" in err and "3/3" in err


def test_sgd_and_non_foldable_architectures_train_on_the_portable_path() -> None:
    ds = dataset(16)
    strided = paper_policy(architecture=PaperArchitecture(conv_channels=2, hidden=8, stride=3))
    assert not fastpath.supports(strided)  # falls back to the portable path
    cfg = TrainingConfig(iterations=3, batch_size=8, optimizer="sgd", progress=False)
    losses = train(strided, ds, cfg)
    assert len(losses) == 3 and all(np.isfinite(losses))
    assert not fastpath.supports(keypoint_policy())


# -- predictions and the ε test ------------------------------------------------------------


def test_predict_on_a_dataset_equals_the_networks_forward() -> None:
    """The keypoint network reads the dataset's cached pooled frames and its states."""
    ds = dataset(10, state_term=True)
    for policy in (keypoint_policy(pool=4), keypoint_policy(pool=2), paper_policy(0, STRIDED)):
        x = preprocess.unpack_to_tensor(ds.packed)
        feats = preprocess.state_features(ds.states) if policy.uses_state else None
        with torch.no_grad():
            ref = policy(x, feats).numpy()
        np.testing.assert_allclose(predict(policy, ds, batch_size=4), ref, rtol=1e-4, atol=1e-6)
        frames, _, states = square_problem(10, 0, state_term=True)
        np.testing.assert_allclose(predict(policy, frames, states), ref, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("network", ["keypoint", "paper"])
def test_mean_loss_on_frames_equals_mean_loss_on_the_dataset(network: str) -> None:
    frames, controls, states = square_problem(10, seed=5, state_term=True)
    ds = LabelledDataset()
    ds.add(frames, controls, states=states, tier="analytical")
    policy = keypoint_policy() if network == "keypoint" else paper_policy(0, STRIDED)
    a = mean_loss(policy, ds)
    b = mean_loss(policy, frames, controls, states)
    assert a == pytest.approx(b, rel=1e-5)
    x = preprocess.frames_to_tensor(frames)
    feats = preprocess.state_features(states) if policy.uses_state else None
    with torch.no_grad():
        ref = float(surrogate_loss(policy(x, feats), torch.from_numpy(ds.controls)))
    assert a == pytest.approx(ref, rel=1e-4)
    with pytest.raises(ValueError, match="needs controls_physical"):
        mean_loss(policy, frames)
    with pytest.raises(ValueError, match="at least one frame"):
        mean_loss(policy, LabelledDataset())
    with pytest.raises(ValueError, match=r"\(10, 4\)"):
        mean_loss(policy, frames, controls[:3], states)
    if policy.uses_state:
        with pytest.raises(ValueError, match="reads the robot's state"):
            mean_loss(policy, frames, controls)


@pytest.mark.slow
@pytest.mark.usefixtures("fast_path")
def test_papers_network_learns_a_known_function_on_the_fast_path() -> None:
    torch.set_num_threads(2)
    ds = dataset(48)
    policy = paper_policy(architecture=PaperArchitecture())
    before = mean_loss(policy, ds)
    train(policy, ds, TrainingConfig(iterations=25, batch_size=16, optimizer="sgd", progress=False))
    assert mean_loss(policy, ds) < 0.3 * before


@pytest.mark.slow
@pytest.mark.usefixtures("fast_path")
def test_papers_network_fast_gradients_equal_autograd() -> None:
    torch.set_num_threads(2)
    frames, controls, _ = square_problem(4, seed=6)
    labels = torch.from_numpy(controls / STEP_BOUNDS).float()
    ref, fast = _reference_and_fast_gradients(
        paper_policy(architecture=PaperArchitecture()), frames, labels
    )
    for name, r in ref.items():
        f, r = fast[name].double(), r.double()
        assert float((f * r).sum() / (f.norm() * r.norm())) > 0.999, name


def test_each_member_of_an_ensemble_learns_from_its_own_error() -> None:
    ds = dataset(64, state_term=True)
    # without the goal's offset from the gripper, which this dataset's random frames scramble
    policy = keypoint_policy(members=3, gripper_goal=False)
    before = mean_loss(policy, ds)
    cfg = TrainingConfig(iterations=60, batch_size=16, lr=0.01, progress=False)
    train(policy, ds, cfg)
    assert mean_loss(policy, ds) < 0.1 * before
    frames = policy.pooled_input(ds.pooled(policy.architecture.pool)[:32])
    with torch.no_grad():
        members = policy.forward_members(frames, preprocess.state_features(ds.states[:32]))
    labels = torch.from_numpy(ds.controls[:32])
    for m in range(3):  # not only their median: every member fits the labels
        assert ((members[:, m] - labels) ** 2).sum(1).mean() < 0.2 * before, m


def test_random_shift_moves_each_frame_by_its_own_bounded_offset() -> None:
    x = torch.zeros(6, 3, 20, 20)
    x[:, :, 10, 10] = 1.0  # one bright pixel, away from the edges
    g = torch.Generator().manual_seed(0)
    moved = random_shift(x, 3, g)
    assert moved.shape == x.shape
    where = [tuple(torch.nonzero(m[0])[0].tolist()) for m in moved]
    assert all(abs(r - 10) <= 3 and abs(c - 10) <= 3 for r, c in where)
    assert len(set(where)) > 1  # each frame its own offset
    assert torch.equal(random_shift(x, 0, g), x)
    # the same as padding with the edges repeated and cutting each frame out at its offset
    counts = torch.randint(0, 5, (4, 3, 9, 11), dtype=torch.uint8)
    moved = random_shift(counts, 2, torch.Generator().manual_seed(1))
    assert moved.dtype == torch.uint8 and moved.is_contiguous(memory_format=torch.channels_last)
    padded = F.pad(counts.float(), (2,) * 4, mode="replicate")
    offsets = torch.randint(0, 5, (4, 2), generator=torch.Generator().manual_seed(1)).tolist()
    for k, (i, j) in enumerate(offsets):
        assert torch.equal(moved[k].float(), padded[k, :, i : i + 9, j : j + 11]), k
    with pytest.raises(ValueError, match="shift must be an integer in 0-16"):
        TrainingConfig(shift=-1)


def test_the_hindsight_turn_is_what_the_roll_outs_labels_turn_from_each_frame_on() -> None:
    """Three frames of one roll-out (given out of order) turning +1, +1, +0.5 steps, then one
    frame of no roll-out: its own label; a turn past the table's limit is not a candidate."""
    from backend.learning.policy import TURN_CANDIDATES

    step = float(STEP_BOUNDS[3])
    ds = LabelledDataset()
    frames = np.zeros((4, 250, 250, 3), np.uint8)
    controls = np.zeros((4, 4))
    controls[:, 3] = np.array([0.5, 1.0, 1.0, -1.0]) * step
    states = np.zeros((4, 4))
    ds.add(frames[:3], controls[:3], states=states[:3], tier="sim_expert", rollout_id=7,
           t=np.array([2, 0, 1]))  # fmt: skip
    ds.add(frames[3:], controls[3:], states=states[3:] + [0, 0, 0, -3.1], tier="sim_expert")
    turns = TURN_CANDIDATES.double().numpy()[hindsight_turns(ds)]
    np.testing.assert_allclose(turns[:3], np.radians([10, 40, 20]))  # 7.5, 37.5, 22.5 degrees
    assert turns[3] == pytest.approx(0.0)  # -15 degrees would pass the table's -pi limit


def test_a_turn_candidates_network_trains_with_its_choice_taught_in_hindsight() -> None:
    ds = dataset(32, seed=3)
    policy = keypoint_policy(turn_candidates=True)
    config = TrainingConfig(iterations=3, batch_size=8, progress=False, turn_choice_weight=1.0)
    losses = train(policy, ds, config)
    assert len(losses) == 3 and all(np.isfinite(losses))
    # the choice's cross-entropy is in the loss: near log(36) for a new, near-uniform scorer
    alone = train(
        keypoint_policy(turn_candidates=True),
        ds,
        dataclasses.replace(config, turn_choice_weight=0.0),
    )
    assert losses[0] - alone[0] == pytest.approx(np.log(36), abs=0.5)
    assert "turn_log_weights" not in policy.__dict__  # the last batch's graph is not kept
    with pytest.raises(ValueError, match="turn_choice_weight"):
        TrainingConfig(turn_choice_weight=-1.0)
