"""Fast inference (background subtraction for one frame, batched product for many) computes the
reference forward() on frames rendered by the simulator: clutter, camera noise, a big arm, a
weight update."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from backend.learning import fastpath, preprocess
from backend.learning.policy import Policy, PolicyArchitecture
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
def policy() -> Policy:
    torch.manual_seed(0)
    p = Policy().eval()
    with torch.no_grad():
        p.fc2.weight *= 20  # outputs spread over (-1, 1), so the tolerance below means something
    return p


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    return _scene_frames(12)


def _reference(policy: Policy, frames: np.ndarray) -> torch.Tensor:
    with torch.no_grad():
        return policy(preprocess.frames_to_tensor(frames))


def _assert_close(fast: torch.Tensor, ref: torch.Tensor) -> None:
    # bf16 conv features, int8 gathered fc1 rows (bf16 where the int8 kernel is missing);
    # float32 accumulation. Measured ~0.5% of the output range; allowed 2%.
    assert fast.shape == ref.shape and fast.dtype == torch.float32
    err = (fast - ref).abs().max().item()
    assert err < 0.02 * ref.abs().max().item(), err


def _single(policy: Policy, frames: np.ndarray) -> torch.Tensor:
    return torch.cat([fastpath.fast_act(policy, f) for f in frames])


def test_single_frames_and_batches_equal_the_reference_on_scene_frames(
    policy: Policy, frames: np.ndarray
) -> None:
    ref = _reference(policy, frames)
    assert ref.std(0).min() > 0.05  # the frames differ and so do the controls
    _assert_close(_single(policy, frames), ref)
    _assert_close(fastpath.fast_act(policy, frames), ref)
    acted = np.stack([policy.act(f) for f in frames[:3]])
    np.testing.assert_allclose(
        normalise_control(acted), ref[:3].double().numpy(), atol=0.02 * ref.abs().max().item()
    )


def test_scene_frames_change_a_minority_of_the_features(policy: Policy, frames: np.ndarray) -> None:
    """The premise of the single-frame path: table, wall and base are the static background."""
    delta = fastpath._inference_net(policy).frame_delta()
    shares = [len(delta.changed_features(b)[0]) for b in preprocess.binarise(frames)]
    share = np.median(shares) / policy.architecture.features
    assert 0.02 < share < 0.3, share  # about 0.19 with 8 objects
    # Turning the table moves the goal (carried along) and the table's mark, nothing else.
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


def test_camera_noise_and_a_big_arm_stay_exact(policy: Policy) -> None:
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


def test_background_alone_gives_the_background_term(policy: Policy) -> None:
    bg = fastpath.background_frame()[None]
    _assert_close(fastpath.fast_act(policy, bg), _reference(policy, bg))


def test_single_frame_path_follows_weight_updates(policy: Policy, frames: np.ndarray) -> None:
    p = Policy()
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


def test_bf16_rows_where_the_int8_kernel_is_missing(
    policy: Policy, frames: np.ndarray, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(fastpath, "_has_int8_embedding_bag", lambda: False)
    p = Policy()
    p.load_state_dict(policy.state_dict())
    _assert_close(_single(p, frames[:4]), _reference(p, frames[:4]))
    assert fastpath._inference_net(p).frame_delta()._rows.dtype == torch.bfloat16


@pytest.mark.parametrize(
    "architecture",
    [
        PolicyArchitecture(kernel=8, conv_channels=3, hidden=16),  # folded by 3, padded input
        PolicyArchitecture(kernel=10, hidden=16),  # 241 outputs a side: no folding
        PolicyArchitecture(kernel=5, stride=2, hidden=16),  # no fast path: the reference
    ],
)
def test_other_architectures_act_as_their_reference(
    architecture: PolicyArchitecture, frames: np.ndarray
) -> None:
    torch.manual_seed(1)
    p = Policy(architecture).eval()
    with torch.no_grad():
        p.fc2.weight *= 20
    _assert_close(_single(p, frames[:4]), _reference(p, frames[:4]))
