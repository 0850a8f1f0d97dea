"""Fast inference (background subtraction for one frame, batched product for many) computes the
paper's network's float32 forward() on frames rendered by the simulator: clutter, camera noise, a
big arm, a weight update. The fast path's tests skip where it is unavailable (the `fast_path`
fixture); where it is, fast_act falls back to forward() for what the fast path does not run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from backend.learning import fastpath, preprocess
from backend.learning.policy import PaperArchitecture, PaperPolicy
from backend.sim import render, scenes
from backend.sim.limits import JOINT_LIMITS, STEP_BOUNDS, normalise_control
from backend.sim.world import World


def _scene_frames(n: int, *, seed: int = 0, noise: float = 0.0) -> np.ndarray:
    """Frames of simulator scenes with 8 clutter objects, the arm and turntable moving."""
    rng = np.random.default_rng(seed)
    frames: list[np.ndarray] = []
    while len(frames) < n:
        world = World(scenes.sample_scene(rng, clutter=(8, 8)))
        for _ in range(4):
            control = rng.uniform(-1, 1, 4) * STEP_BOUNDS
            control[1] = abs(control[1])  # reach into the table
            for _ in range(3):
                world.step(control)
            frames.append(render.render(world, noise=noise, rng=rng))
    return np.stack(frames[:n])


@pytest.fixture(scope="module")
def policy() -> PaperPolicy:
    torch.manual_seed(0)
    p = PaperPolicy().eval()
    with torch.no_grad():
        p.fc2.weight *= 20  # outputs spread over (-1, 1), so the tolerance below means something
    return p


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    return _scene_frames(12)


def _reference(policy: PaperPolicy, frames: np.ndarray) -> torch.Tensor:
    with torch.no_grad():
        return policy(preprocess.frames_to_tensor(frames))


def _assert_close(fast: torch.Tensor, ref: torch.Tensor) -> None:
    # bf16 conv features, int8 gathered fc1 rows (bf16 where the int8 kernel is missing);
    # float32 accumulation. Measured ~0.5% of the output range; allowed 2%.
    assert fast.shape == ref.shape and fast.dtype == torch.float32
    err = (fast - ref).abs().max().item()
    assert err < 0.02 * ref.abs().max().item(), err


def _single(policy: PaperPolicy, frames: np.ndarray) -> torch.Tensor:
    return torch.cat([fastpath.fast_act(policy, f) for f in frames])


@pytest.mark.usefixtures("fast_path")
def test_single_frames_and_batches_equal_the_reference_on_scene_frames(
    policy: PaperPolicy, frames: np.ndarray
) -> None:
    ref = _reference(policy, frames)
    assert ref.std(0).min() > 0.05  # the frames differ and so do the controls
    _assert_close(_single(policy, frames), ref)
    _assert_close(fastpath.fast_act(policy, frames), ref)
    acted = np.stack([policy.act(f) for f in frames[:3]])
    np.testing.assert_allclose(
        normalise_control(acted), ref[:3].double().numpy(), atol=0.02 * ref.abs().max().item()
    )


@pytest.mark.usefixtures("fast_path")
def test_scene_frames_change_a_minority_of_the_features(
    policy: PaperPolicy, frames: np.ndarray
) -> None:
    """The premise of the single-frame path: table, wall and base are the static background."""
    delta = fastpath._inference_net(policy).frame_delta()
    shares = [len(delta.changed_features(b)[0]) for b in preprocess.binarise(frames)]
    share = np.median(shares) / policy.architecture.features
    assert 0.02 < share < 0.3, share  # about 0.19 with 8 objects


def test_turning_the_table_moves_only_the_goal_and_the_tables_mark() -> None:
    """The background a single frame is compared with stays put when the table turns."""
    world = World(scenes.sample_scene(np.random.default_rng(1), clutter=(0, 0)))
    before = preprocess.binarise(render.render(world))
    world.step(np.array([0.0, 0.0, 0.0, STEP_BOUNDS[3]]))
    after = preprocess.binarise(render.render(world))
    moved = (before != after).any(-1)
    assert moved.any()
    for colour in (render.GOAL, render.TABLE_MARK):
        code = np.array(render.binary_code(colour), dtype=bool)
        moved &= ~((before == code).all(-1) | (after == code).all(-1))
    assert not moved.any()


@pytest.mark.usefixtures("fast_path")
def test_camera_noise_and_a_big_arm_stay_exact(policy: PaperPolicy) -> None:
    noisy = _scene_frames(6, seed=2, noise=0.05)
    _assert_close(_single(policy, noisy), _reference(policy, noisy))
    # the arm fully extended and wide open, at both rotation limits, then a frame mostly arm
    rng = np.random.default_rng(3)
    states = [
        np.array([rot, JOINT_LIMITS[1, 1], JOINT_LIMITS[2, 1], 0.3]) for rot in JOINT_LIMITS[0]
    ]
    big = [render.render_state(s, np.array([0.05, 0.1]), 0.03) for s in states]
    covered = render.render_state(states[0], np.array([0.05, 0.1]), 0.03)
    covered[20:230, 10:240] = render.GRIPPER
    big += [covered, rng.integers(0, 256, covered.shape, dtype=np.uint8)]
    big = np.stack(big)
    _assert_close(_single(policy, big), _reference(policy, big))


@pytest.mark.usefixtures("fast_path")
def test_background_alone_gives_the_background_term(policy: PaperPolicy) -> None:
    bg = fastpath.background_frame()[None]
    _assert_close(fastpath.fast_act(policy, bg), _reference(policy, bg))


@pytest.mark.usefixtures("fast_path")
def test_single_frame_path_follows_weight_updates(policy: PaperPolicy, frames: np.ndarray) -> None:
    p = PaperPolicy()
    p.load_state_dict(policy.state_dict())
    before = _single(p, frames[:3])
    # a fused optimizer changes fc1 and the conv in place without bumping version counters
    p.zero_grad()
    p(preprocess.frames_to_tensor(frames[:3])).pow(2).sum().backward()
    torch.optim.SGD(p.parameters(), lr=0.5, fused=True).step()
    after = _single(p, frames[:3])
    ref = _reference(p, frames[:3])
    assert (after - before).abs().max() > 0.05
    _assert_close(after, ref)


@pytest.mark.usefixtures("fast_path")
def test_bf16_rows_where_the_int8_kernel_is_missing(
    policy: PaperPolicy, frames: np.ndarray, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(fastpath, "_has_int8_embedding_bag", lambda: False)
    p = PaperPolicy()
    p.load_state_dict(policy.state_dict())
    _assert_close(_single(p, frames[:4]), _reference(p, frames[:4]))
    assert fastpath._inference_net(p).frame_delta()._rows.dtype == torch.bfloat16


@pytest.mark.parametrize(
    "architecture",
    [
        PaperArchitecture(kernel=8, conv_channels=3, hidden=16),  # folded by 3, padded input
        PaperArchitecture(kernel=10, hidden=16),  # 241 outputs a side: no folding
        PaperArchitecture(kernel=5, stride=2, hidden=16),  # no fast path: forward() itself
    ],
)
def test_other_architectures_act_as_their_reference(
    architecture: PaperArchitecture, frames: np.ndarray
) -> None:
    torch.manual_seed(1)
    p = PaperPolicy(architecture).eval()
    assert fastpath.supports(p) == (fastpath.available() and architecture.stride == 1)
    with torch.no_grad():
        p.fc2.weight *= 20
    _assert_close(_single(p, frames[:4]), _reference(p, frames[:4]))
