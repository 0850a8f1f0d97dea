"""The policy networks: the paper's and the keypoint network, acting in physical units with the
robot's state, save/load of either (and of format-1 files), the paper's fast forward."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from backend.learning import fastpath, preprocess
from backend.learning.policy import (
    DEFAULT_NETWORK,
    FORMAT,
    GLIMPSE_ANGLES,
    TURN_CANDIDATES,
    KeypointArchitecture,
    KeypointPolicy,
    Network,
    PaperArchitecture,
    PaperPolicy,
    Policy,
    PolicyController,
    architecture_from_dict,
    architecture_to_dict,
    build_policy,
    candidate_lanes,
    device,
    goal_in_gripper,
    grid_coordinates,
    lane_glimpse,
    spatial_softmax,
    table_frame_view,
)
from backend.learning.training import frame_measures
from backend.sim import robot
from backend.sim.camera import world_to_pixel
from backend.sim.limits import JOINT_LIMITS, STEP_BOUNDS
from backend.sim.render import render_state
from backend.supervisors.base import Observation

SMALL_KEYPOINT = {"channels": 8, "keypoints": 4, "hidden": 16}
# The arm pulled back, the gripper at its narrowest.
RETRACTED = np.array([0.0, JOINT_LIMITS[1, 0], JOINT_LIMITS[2, 0], 0.0])


def _frames(n: int, seed: int = 0) -> np.ndarray:
    """Blocky frames like the renderer's: a few flat-coloured rectangles on a background."""
    rng = np.random.default_rng(seed)
    frames = np.empty((n, 250, 250, 3), np.uint8)
    for f in frames:
        f[:] = rng.integers(0, 256, 3)
        for _ in range(6):
            y, x = rng.integers(0, 220, 2)
            h, w = rng.integers(10, 60, 2)
            f[y : y + h, x : x + w] = rng.integers(0, 256, 3)
    return frames


def _states(n: int, seed: int = 0) -> np.ndarray:
    """Robot states within the joint limits, the turntable anywhere in (-pi, pi)."""
    rng = np.random.default_rng(seed)
    lo, hi = JOINT_LIMITS[:3, 0], JOINT_LIMITS[:3, 1]
    return np.column_stack([rng.uniform(lo, hi, (n, 3)), rng.uniform(-np.pi, np.pi, n)])


def keypoint_policy(seed: int = 0, **settings) -> KeypointPolicy:
    torch.manual_seed(seed)
    p = build_policy("keypoint", **{**SMALL_KEYPOINT, **settings})
    with torch.no_grad():  # a new policy holds still; spread its outputs so comparisons mean much
        p.trunk[-1].weight.mul_(20)  # peaked feature maps: keypoints that move with the frame
        p.head[-1].weight.mul_(100)
    return p.eval()


@pytest.fixture(scope="module")
def policy() -> PaperPolicy:
    torch.manual_seed(0)
    return PaperPolicy().eval()


# -- networks and their shapes -------------------------------------------------------------


def test_the_papers_network_is_the_paper_preset() -> None:
    a = PaperArchitecture()
    assert (a.conv_channels, a.kernel, a.hidden, a.stride) == (5, 11, 128, 1)
    assert a.conv_out == 240 and a.features == 5 * 240 * 240
    p = build_policy("paper")
    assert isinstance(p, PaperPolicy) and p.network == Network.PAPER == "paper"
    assert not p.uses_state
    assert p.conv.weight.shape == (5, 3, 11, 11)
    assert p.fc1.weight.shape == (128, 288_000)
    assert p.fc2.weight.shape == (4, 128)


def test_the_default_network_is_the_keypoint_network_and_reads_the_state() -> None:
    assert DEFAULT_NETWORK == Network.KEYPOINT
    p = build_policy()
    assert isinstance(p, KeypointPolicy) and p.network == "keypoint"
    assert p.architecture == KeypointArchitecture()
    assert p.uses_state
    small = build_policy("keypoint", **SMALL_KEYPOINT, use_state=False, gripper_goal=False)
    assert small.architecture == KeypointArchitecture(
        **SMALL_KEYPOINT, use_state=False, gripper_goal=False
    )
    assert not small.uses_state
    # an architecture object builds its own network
    assert isinstance(build_policy(PaperArchitecture(stride=4, hidden=16)), PaperPolicy)


def test_architectures_round_trip_through_their_saved_form() -> None:
    for a in (PaperArchitecture(stride=4, hidden=16), KeypointArchitecture(**SMALL_KEYPOINT)):
        d = architecture_to_dict(a)
        assert d["network"] == a.network.value
        assert architecture_from_dict(d) == a
    # the saved form of a format-1 file names no network: it is the paper's
    assert architecture_from_dict({"hidden": 16, "stride": 4}) == PaperArchitecture(
        hidden=16, stride=4
    )


@pytest.mark.parametrize(
    ("network", "kwargs", "message"),
    [
        ("paper", {"conv_channels": 0}, "conv_channels"),
        ("paper", {"kernel": 251}, "larger than the image"),
        ("paper", {"hidden": 2.5}, "hidden"),
        ("paper", {"stride": -1}, "stride"),
        ("paper", {"in_channels": 1}, "in_channels"),
        ("keypoint", {"channels": 0}, "channels"),
        ("keypoint", {"keypoints": True}, "keypoints"),
        ("keypoint", {"pool": 9}, "pool must be at most 8"),
        ("keypoint", {"use_state": 1}, "use_state must be true or false"),
        ("keypoint", {"gripper_goal": True, "use_state": False}, "gripper_goal needs use_state"),
    ],
)
def test_bad_architecture_is_refused(network: str, kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        build_policy(network, **kwargs)


def test_unknown_networks_and_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown network 'resnet'; this code knows"):
        build_policy("resnet")
    with pytest.raises(ValueError, match="unknown paper architecture settings: depth"):
        architecture_from_dict({"network": "paper", "depth": 3})
    with pytest.raises(ValueError, match="unknown keypoint architecture settings: kernel"):
        build_policy("keypoint", kernel=11)


# -- the paper's network -------------------------------------------------------------------


def test_forward_gives_normalised_controls(policy: PaperPolicy) -> None:
    x = preprocess.frames_to_tensor(_frames(3))
    with torch.no_grad():
        out = policy(x)
    assert out.shape == (3, 4)
    assert (out.abs() <= 1).all()


def test_act_returns_a_physical_control_within_the_step_bounds(policy: PaperPolicy) -> None:
    frames = _frames(4)
    one = policy.act(frames[0])
    batch = policy.act_batch(frames)
    assert one.shape == (4,) and one.dtype == np.float64
    assert batch.shape == (4, 4)
    assert (np.abs(batch) <= STEP_BOUNDS + 1e-12).all()
    # one frame goes by background subtraction (fast path), a batch by one product: same function
    np.testing.assert_allclose(one, batch[0], atol=0.02 * STEP_BOUNDS.max())
    with torch.no_grad():
        reference = policy(preprocess.frames_to_tensor(frames)).double().numpy() * STEP_BOUNDS
    # the fast (bfloat16) forward, where it runs, computes the same function to bf16 precision
    np.testing.assert_allclose(batch, reference, atol=0.02 * STEP_BOUNDS.max())
    # the paper's network ignores the state
    np.testing.assert_array_equal(policy.act(frames[0], _states(1)[0]), one)
    with pytest.raises(ValueError, match="frame must be"):
        policy.act(frames)


@pytest.mark.usefixtures("fast_path")
def test_fast_forward_matches_the_reference_forward(policy: PaperPolicy) -> None:
    assert fastpath.supports(policy)
    x = preprocess.frames_to_tensor(_frames(6, seed=3))
    with torch.no_grad():
        ref = policy(x)
    fast = fastpath.fast_forward(policy, x)
    packed = preprocess.pack_frames(preprocess.binarise(_frames(6, seed=3)))
    fast_packed = fastpath.fast_forward_packed(policy, packed)
    assert fast.dtype == torch.float32
    assert not torch.equal(fast, ref)  # it is the bf16 path, not the module
    # tolerance of bfloat16 products (8-bit mantissa) accumulated in float32
    assert (fast - ref).abs().max() < 0.01 + 0.02 * ref.abs().max()
    assert torch.equal(fast, fast_packed)


@pytest.mark.usefixtures("fast_path")
def test_fast_inference_cache_follows_weight_changes(policy: PaperPolicy) -> None:
    x = preprocess.frames_to_tensor(_frames(2, seed=5))
    p = PaperPolicy()
    p.load_state_dict(policy.state_dict())
    before = fastpath.fast_forward(p, x)
    with torch.no_grad():
        p.fc2.bias += 0.5
    after = fastpath.fast_forward(p, x)
    with torch.no_grad():
        ref = p(x)
    assert not torch.allclose(before, after)
    assert (after - ref).abs().max() < 0.02 + 0.02 * ref.abs().max()
    # torch's fused optimizers update in place without bumping the version counter
    p.zero_grad()
    p(x).sum().backward()
    torch.optim.SGD(p.parameters(), lr=0.5, fused=True).step()
    with torch.no_grad():
        ref = p(x)
    moved = fastpath.fast_forward(p, x)
    assert (moved - ref).abs().max() < 0.02 + 0.02 * ref.abs().max()


def test_the_fast_path_runs_only_the_papers_stride_1_network_where_available(
    policy: PaperPolicy, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert fastpath.supports(policy) == fastpath.available()
    assert not fastpath.supports(build_policy(PaperArchitecture(stride=4, hidden=16)))
    assert not fastpath.supports(keypoint_policy())
    monkeypatch.setenv(fastpath.PORTABLE_ENV, "1")
    assert fastpath.portable_forced() and not fastpath.available()
    assert not fastpath.supports(policy)
    # forced portable, acting is the module's own float32 forward, exactly
    frames = _frames(2, seed=4)
    with torch.no_grad():
        ref = policy(preprocess.frames_to_tensor(frames)).double().numpy() * STEP_BOUNDS
    np.testing.assert_allclose(policy.act_batch(frames), ref, rtol=1e-6, atol=1e-9)
    monkeypatch.setenv(fastpath.PORTABLE_ENV, "0")
    assert not fastpath.portable_forced()


def test_save_load_round_trip_keeps_outputs_and_metadata(policy: PaperPolicy, tmp_path) -> None:
    path = policy.save(tmp_path / "run" / "policy.pt", version=4, extra={"tier": "sim_crowd"})
    back = Policy.load(path)
    assert isinstance(back, PaperPolicy)
    assert back.device == torch.device("cpu")
    assert back.version == 4
    assert back.metadata["extra"] == {"tier": "sim_crowd"}
    assert back.metadata["architecture"]["network"] == "paper"
    assert back.metadata["architecture"]["kernel"] == 11
    assert back.metadata["format_version"] == 2
    np.testing.assert_allclose(back.metadata["step_bounds"], STEP_BOUNDS)
    for name, tensor in policy.state_dict().items():
        assert torch.equal(tensor, back.state_dict()[name])
    frames = _frames(2, seed=1)
    assert np.array_equal(back.act_batch(frames), policy.act_batch(frames))


def test_non_default_architecture_round_trips(tmp_path) -> None:
    a = PaperArchitecture(conv_channels=3, kernel=7, hidden=16, stride=2)
    p = build_policy(a)
    back = Policy.load(p.save(tmp_path / "small.pt", version=0))
    assert back.architecture == a
    frames = _frames(2)
    np.testing.assert_allclose(back.act_batch(frames), p.act_batch(frames))


def _format_1_file(policy: PaperPolicy, path) -> None:
    """What the code before the keypoint network wrote: no network name, format version 1."""
    a = policy.architecture
    payload = {
        "format": FORMAT,
        "format_version": 1,
        "architecture": {
            "conv_channels": a.conv_channels,
            "kernel": a.kernel,
            "hidden": a.hidden,
            "stride": a.stride,
            "image_size": a.image_size,
            "in_channels": a.in_channels,
        },
        "step_bounds": [float(b) for b in STEP_BOUNDS],
        "version": 3,
        "extra": {},
        "state_dict": {k: v.detach().cpu() for k, v in policy.state_dict().items()},
    }
    torch.save(payload, path)


def test_a_format_1_file_still_loads_as_the_papers_network(tmp_path) -> None:
    torch.manual_seed(2)
    old = build_policy(PaperArchitecture(conv_channels=2, hidden=16, stride=4))
    _format_1_file(old, tmp_path / "old.pt")
    back = Policy.load(tmp_path / "old.pt")
    assert isinstance(back, PaperPolicy)
    assert back.architecture == old.architecture
    assert back.version == 3 and back.metadata["format_version"] == 1
    for name, tensor in old.state_dict().items():
        assert torch.equal(tensor, back.state_dict()[name])
    frames = _frames(2, seed=6)
    np.testing.assert_array_equal(back.act_batch(frames), old.act_batch(frames))


def test_load_refuses_missing_foreign_newer_and_unknown_network_files(tmp_path) -> None:
    with pytest.raises(ValueError, match="no policy file"):
        Policy.load(tmp_path / "nothing.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(ValueError, match="not a Ladder policy"):
        Policy.load(tmp_path / "foreign.pt")
    (tmp_path / "garbage.pt").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not a readable policy file"):
        Policy.load(tmp_path / "garbage.pt")
    small = build_policy(PaperArchitecture(kernel=5, stride=5, hidden=4))
    path = small.save(tmp_path / "p.pt", version=1)
    payload = torch.load(path, weights_only=True)
    payload["format_version"] = 99
    torch.save(payload, tmp_path / "newer.pt")
    with pytest.raises(ValueError, match=r"format version 99, this code reads versions 1 and 2"):
        Policy.load(tmp_path / "newer.pt")
    payload["format_version"] = 2
    payload["architecture"]["network"] = "transformer"
    torch.save(payload, tmp_path / "unknown.pt")
    with pytest.raises(ValueError, match=r"unknown\.pt: unknown network 'transformer'"):
        Policy.load(tmp_path / "unknown.pt")
    with pytest.raises(ValueError, match="version"):
        small.save(tmp_path / "q.pt", version=-1)


def test_policy_controller_acts_where_a_supervisor_is_expected(policy: PaperPolicy) -> None:
    frame = _frames(1, seed=2)[0]
    controller = PolicyController(policy)
    obs = Observation(state=np.zeros(4), frame=frame)
    np.testing.assert_array_equal(controller.control(obs), policy.act(frame))


def test_device_is_cuda_only_when_present() -> None:
    assert device().type == ("cuda" if torch.cuda.is_available() else "cpu")


def test_policy_pickles_after_fast_inference(policy: PaperPolicy) -> None:
    frame = _frames(1, seed=7)[0]
    control = policy.act(frame)  # builds the fast path's cache where it runs
    clone = pickle.loads(pickle.dumps(policy))
    np.testing.assert_array_equal(clone.act(frame), control)
    np.testing.assert_array_equal(copy.deepcopy(policy).act(frame), control)


# -- the keypoint network ------------------------------------------------------------------


def test_keypoint_policy_acts_on_the_frame_and_the_robots_state() -> None:
    p = keypoint_policy()
    frames, states = _frames(3, seed=8), _states(3, seed=8)
    batch = p.act_batch(frames, states)
    assert batch.shape == (3, 4) and batch.dtype == np.float64
    assert (np.abs(batch) <= STEP_BOUNDS + 1e-12).all()
    one = p.act(frames[0], states[0])
    assert one.shape == (4,)
    np.testing.assert_allclose(one, batch[0], rtol=1e-5, atol=1e-7 * STEP_BOUNDS.max())
    # the state is an input: another state, another control, from the same frame
    other = states[0] + np.array([0.3, 0.02, 0.01, 1.5])
    assert np.abs(p.act(frames[0], other) - one).max() > 1e-3 * STEP_BOUNDS.max()
    # ... and so is the frame (an untrained network's keypoints sit near the image's centre, so
    # it moves the control only a little; float32 rounding is far smaller still)
    assert np.abs(p.act(frames[1], states[0]) - one).max() > 1e-5 * STEP_BOUNDS.max()
    # the turntable goes in as its sine and cosine: -pi and pi are the same pose
    at_pi, at_minus_pi = states[0].copy(), states[0].copy()
    at_pi[3], at_minus_pi[3] = np.pi, -np.pi
    np.testing.assert_allclose(p.act(frames[0], at_pi), p.act(frames[0], at_minus_pi), atol=1e-6)
    with pytest.raises(ValueError, match="reads the robot's state"):
        p.act(frames[0])
    with pytest.raises(ValueError, match="3 frames need 3 states, got 2"):
        p.act_batch(frames, states[:2])
    # a keypoint network that does not read the state acts on the frame alone
    blind = keypoint_policy(use_state=False, gripper_goal=False)
    np.testing.assert_array_equal(blind.act(frames[0]), blind.act(frames[0], states[0]))


@pytest.mark.parametrize("pool", [1, 2, 3])
def test_keypoint_acting_on_pooled_counts_equals_its_forward(pool: int) -> None:
    """act pools the binarised frame by block counts; forward() by avg_pool2d: one function."""
    p = keypoint_policy(pool=pool)
    frames, states = _frames(2, seed=9), _states(2, seed=9)
    with torch.no_grad():
        ref = p(preprocess.frames_to_tensor(frames), preprocess.state_features(states))
        acted = p.act_normalised(frames, states)
    torch.testing.assert_close(acted, ref, rtol=1e-4, atol=1e-5)


def test_keypoint_policy_save_load_round_trip(tmp_path) -> None:
    p = keypoint_policy(seed=3, pool=3)
    path = p.save(tmp_path / "kp" / "policy.pt", version=2, extra={"tier": "sim_expert"})
    back = Policy.load(path)
    assert isinstance(back, KeypointPolicy)
    assert back.architecture == p.architecture
    assert back.metadata["architecture"] == {"network": "keypoint", **vars(p.architecture)}
    assert back.version == 2 and back.metadata["extra"] == {"tier": "sim_expert"}
    for name, tensor in p.state_dict().items():
        assert torch.equal(tensor, back.state_dict()[name]), name
    frames, states = _frames(2, seed=10), _states(2, seed=10)
    np.testing.assert_array_equal(back.act_batch(frames, states), p.act_batch(frames, states))
    obs = Observation(state=states[0], frame=frames[0])
    np.testing.assert_array_equal(PolicyController(back).control(obs), p.act(frames[0], states[0]))
    clone = pickle.loads(pickle.dumps(back))
    np.testing.assert_array_equal(clone.act(frames[0], states[0]), back.act(frames[0], states[0]))


def test_a_new_keypoint_policy_holds_still() -> None:
    torch.manual_seed(0)
    p = build_policy("keypoint", **SMALL_KEYPOINT).eval()
    controls = p.act_batch(_frames(2, seed=11), _states(2, seed=11))
    assert (np.abs(controls) < 0.05 * STEP_BOUNDS).all()


@pytest.mark.parametrize("temperature", [torch.tensor(0.7), torch.linspace(0.5, 2.0, 3)[:, None]])
def test_spatial_softmax_reads_channels_last_maps_alike(temperature: torch.Tensor) -> None:
    maps = torch.randn(4, 3, 6, 9)
    last = maps.contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(
        spatial_softmax(last, temperature), spatial_softmax(maps, temperature)
    )


def test_spatial_softmax_finds_a_peak() -> None:
    maps = torch.zeros(1, 2, 5, 7)
    maps[0, 0, 0, 6] = 50.0  # top right
    maps[0, 1, 4, 0] = 50.0  # bottom left
    points = spatial_softmax(maps, torch.tensor(1.0))
    torch.testing.assert_close(points, torch.tensor([[1.0, -1.0, -1.0, 1.0]]), atol=1e-4, rtol=0)


def test_a_policys_bytes_are_the_file_it_saves_and_load_back(policy: PaperPolicy, tmp_path) -> None:
    data = policy.to_bytes(version=3, extra={"run_id": 7})
    assert policy.save(tmp_path / "p.pt", version=3, extra={"run_id": 7}).read_bytes() == data
    (tmp_path / "copy.pt").write_bytes(data)
    back = Policy.load(tmp_path / "copy.pt")
    assert back.version == 3 and back.metadata["extra"] == {"run_id": 7}
    for name, tensor in policy.state_dict().items():
        assert torch.equal(tensor, back.state_dict()[name])


def test_a_seeded_policy_is_reproducible_and_leaves_the_callers_generator_alone() -> None:
    from backend.learning.spec import seeded_policy

    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    a, b = seeded_policy("keypoint", 5), seeded_policy("keypoint", 5)
    assert torch.equal(torch.random.get_rng_state(), before)
    for name, tensor in a.state_dict().items():
        assert torch.equal(tensor, b.state_dict()[name])


def test_an_ensemble_acts_by_the_median_of_its_independent_members(tmp_path) -> None:
    p = keypoint_policy(seed=4, members=3)
    frames, states = _frames(4, seed=12), _states(4, seed=12)
    x = preprocess.pool_binary(preprocess.binarise(frames), p.architecture.pool)
    s = preprocess.state_features(states)
    with torch.no_grad():
        members = p.forward_members(p.pooled_input(x), s)  # (4, 3, 4)
        acted = p.act_normalised(frames, states)
    assert members.shape == (4, 3, 4)
    torch.testing.assert_close(acted, members.median(dim=1).values)
    # independently initialised: the members disagree
    assert (members[:, 0] - members[:, 1]).abs().max() > 1e-3
    # ... and each is a network of its own: changing one member's head moves only its output
    with torch.no_grad():
        p.head[-1].bias[4:8] += 0.5  # member 1's controls
        moved = p.forward_members(p.pooled_input(x), s)
    torch.testing.assert_close(moved[:, [0, 2]], members[:, [0, 2]])
    assert (moved[:, 1] - members[:, 1]).abs().min() > 1e-4
    path = p.save(tmp_path / "ensemble.pt", version=1)
    back = Policy.load(path)
    assert back.architecture.members == 3
    np.testing.assert_array_equal(back.act_batch(frames, states), p.act_batch(frames, states))


def test_a_one_member_file_from_before_ensembles_still_loads(tmp_path) -> None:
    p = keypoint_policy(seed=5, members=1)
    path = p.save(tmp_path / "old.pt", version=1)
    payload = torch.load(path, weights_only=False)
    del payload["architecture"]["members"]  # as files were written before ensembles
    torch.save(payload, path)
    back = Policy.load(path)
    assert back.architecture.members == 1
    frames, states = _frames(2, seed=13), _states(2, seed=13)
    np.testing.assert_array_equal(back.act_batch(frames, states), p.act_batch(frames, states))


def test_a_keypoint_file_from_before_the_gripper_goal_loads_as_the_network_it_was(tmp_path):
    p = keypoint_policy(seed=6, gripper_goal=False)
    path = p.save(tmp_path / "old.pt", version=1)
    payload = torch.load(path, weights_only=False)
    del payload["architecture"]["gripper_goal"]  # as files were written before the setting
    torch.save(payload, path)
    back = Policy.load(path)
    assert not back.architecture.gripper_goal and KeypointArchitecture().gripper_goal
    frames, states = _frames(2, seed=16), _states(2, seed=16)
    np.testing.assert_array_equal(back.act_batch(frames, states), p.act_batch(frames, states))


def test_the_table_frame_view_turns_the_scene_back_to_where_it_stands_at_angle_zero() -> None:
    """A goal on the table seen after the table turned by φ sits, in the view, where it was."""
    goal, phi = np.array([0.12, 0.1]), 1.1
    turned = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]]) @ goal
    at_zero = render_state(RETRACTED, goal, 0.03)
    at_phi = render_state(RETRACTED + np.array([0, 0, 0, phi]), turned, 0.03)
    x = preprocess.frames_to_tensor(np.stack([at_zero, at_phi]))
    states = np.stack([RETRACTED, RETRACTED + np.array([0, 0, 0, phi])])
    view = table_frame_view(x, preprocess.state_features(states))
    u, v = np.round(world_to_pixel(goal)).astype(int)
    window = (slice(None), slice(v - 12, v + 13), slice(u - 12, u + 13))
    raw_change = (x[1][window] - x[0][window]).abs().mean()
    view_change = (view[1][window] - x[0][window]).abs().mean()
    assert raw_change > 0.1
    assert view_change < 0.2 * raw_change
    torch.testing.assert_close(view[0], x[0], atol=1e-4, rtol=0)  # at φ = 0: the frame itself


def test_a_table_frame_network_reads_six_channels_and_needs_the_state() -> None:
    p = keypoint_policy(table_frame=True)
    assert p.trunk[0].in_channels == 6
    frames, states = _frames(2, seed=12), _states(2, seed=12)
    assert p.act_batch(frames, states).shape == (2, 4)
    with pytest.raises(ValueError, match="table_frame needs use_state"):
        KeypointArchitecture(table_frame=True, use_state=False, gripper_goal=False)


@pytest.mark.parametrize(
    ("clutter_at", "angle_bin"),
    [((0.0, -0.1), 0), ((0.15, 0.05), 24), ((-0.15, 0.05), 8)],  # on the lane, to +x, to -x
)
def test_the_lane_glimpse_centres_on_the_goal_with_angle_zero_toward_the_arm(
    clutter_at: tuple[float, float], angle_bin: int
) -> None:
    """Angle 0 points from the goal toward the arm's base; angles grow toward the image's left
    of that direction (the world's +x is a quarter turn the other way round)."""
    goal = np.array([0.0, 0.05])
    square = np.array([[-0.02, -0.02], [0.02, -0.02], [0.02, 0.02], [-0.02, 0.02]]) + clutter_at
    frame = render_state(RETRACTED, goal, 0.03, square, [4])
    x = F.avg_pool2d(preprocess.frames_to_tensor(frame[None]), 2)
    polar, centre = lane_glimpse(x)
    assert polar.shape == (1, 1, GLIMPSE_ANGLES, 16)
    np.testing.assert_allclose(centre[0].numpy(), grid_coordinates(goal), atol=0.02)
    clutter_by_angle = polar[0, 0].sum(dim=1)
    assert int(clutter_by_angle.argmax()) in {(angle_bin + d) % GLIMPSE_ANGLES for d in (-1, 0, 1)}


def test_a_lane_glimpse_network_acts_and_round_trips(tmp_path) -> None:
    frames, states = _frames(2, seed=13), _states(2, seed=13)
    for settings in ({}, {"image_keypoints": False}):
        torch.manual_seed(0)
        p = build_policy("keypoint", lane_glimpse=True, **SMALL_KEYPOINT, **settings).eval()
        controls = p.act_batch(frames, states)
        back = Policy.load(p.save(tmp_path / "glimpse.pt", version=1))
        np.testing.assert_array_equal(back.act_batch(frames, states), controls)
    assert not hasattr(p, "trunk")  # without image keypoints there is no conv trunk
    with pytest.raises(ValueError, match="image_keypoints false needs lane_glimpse"):
        KeypointArchitecture(image_keypoints=False)


def test_candidate_lanes_see_the_clutter_in_the_way_of_each_turn() -> None:
    """The goal straight ahead of the arm with clutter halfway: turning 0 meets it; a quarter turn
    either way or a half turn (the clutter then behind the goal) does not; reaches are exact."""
    goal = np.array([0.0, 0.05])
    square = np.array([[-0.02, -0.02], [0.02, -0.02], [0.02, 0.02], [-0.02, 0.02]]) + (0.0, -0.1)
    frame = render_state(RETRACTED, goal, 0.03, square, [4])
    x = F.avg_pool2d(preprocess.frames_to_tensor(frame[None]), 2)
    lanes, possible = candidate_lanes(x, preprocess.state_features(RETRACTED[None]))
    assert lanes.shape == (1, len(TURN_CANDIDATES), 24 * 7 + 1) and possible.all()
    clutter = lanes[0, :, :-1].sum(dim=1)
    at = {round(float(np.degrees(t))): i for i, t in enumerate(TURN_CANDIDATES.tolist())}
    assert clutter[at[0]] > 2
    for degrees in (-90, 90, -180):
        assert clutter[at[degrees]] < 0.01 * clutter[at[0]], degrees
    base = np.array([0.0, -0.42])
    np.testing.assert_allclose(lanes[0, at[0], -1], np.linalg.norm(goal - base), atol=3e-3)
    np.testing.assert_allclose(lanes[0, at[-180], -1], np.linalg.norm(-goal - base), atol=3e-3)
    # at the table's limit, turning further that way is not a candidate
    _, at_limit = candidate_lanes(x, preprocess.state_features((RETRACTED + [0, 0, 0, 3.0])[None]))
    assert not at_limit[0, at[30]] and at_limit[0, at[-30]]


def test_a_turn_candidates_network_turns_by_its_scored_candidates_and_learns_them(tmp_path) -> None:
    torch.manual_seed(0)
    p = build_policy("keypoint", turn_candidates=True, **SMALL_KEYPOINT).eval()
    frames, states = _frames(3, seed=14), _states(3, seed=14)
    x = F.avg_pool2d(preprocess.frames_to_tensor(frames), p.architecture.pool)
    features = preprocess.state_features(states)
    turn, spread = p.chosen_turn(x, features)
    out = p.forward_pooled(x, features)
    torch.testing.assert_close(out[:, 3], turn)
    assert torch.all(turn.abs() <= spread + 1e-6) and torch.all(spread <= 1)
    # the turn's loss reaches the scorer: the choice among lanes is learned
    (out[:, 3] - 1).square().sum().backward()
    assert p.turn_scorer[0].weight.grad.abs().sum() > 0
    back = Policy.load(p.save(tmp_path / "turns.pt", version=1))
    np.testing.assert_array_equal(back.act_batch(frames, states), p.act_batch(frames, states))
    for bad in ({"use_state": False, "gripper_goal": False}, {"members": 3}):
        with pytest.raises(ValueError, match="turn_candidates needs use_state and members 1"):
            KeypointArchitecture(turn_candidates=True, **bad)


@pytest.mark.parametrize(
    "state",
    [RETRACTED, np.array([0.5, 0.3, 0.1, 1.0]), np.array([-0.8, 0.25, 0.08, -2.0])],
)
def test_goal_in_gripper_measures_the_goal_from_the_gripper_along_its_axes(state) -> None:
    """From the pooled frame and the arm's rotation: moving the goal moves the offsets by its
    move along and across the gripper (within 3 mm), a lone goal is all seen, and shifting the
    whole frame (training's augmentation) changes nothing."""
    p, ahead, left = robot.arm_frame(state)
    features = preprocess.state_features(state[None])

    def seen_from_gripper(goal: np.ndarray, shift: int = 0) -> np.ndarray:
        x = F.avg_pool2d(preprocess.frames_to_tensor(render_state(state, goal, 0.03)[None]), 2)
        return goal_in_gripper(torch.roll(x, (shift, -shift), (2, 3)), features)[0].numpy()

    first, second = p + 0.15 * ahead + 0.04 * left, p + 0.12 * ahead - 0.05 * left
    a, b = seen_from_gripper(first), seen_from_gripper(second)
    move = first - second
    np.testing.assert_allclose((a - b)[:2] * 0.2, [move @ ahead, move @ left], atol=0.003)
    assert 0.9 < a[2] < 1.15 and 0.9 < b[2] < 1.15
    np.testing.assert_allclose(seen_from_gripper(first, shift=3), a, atol=1e-5)
    assert a[0] > 0  # the goal ahead of the gripper reads ahead


def test_a_gripper_goal_network_reads_three_more_inputs_and_round_trips(tmp_path) -> None:
    torch.manual_seed(0)
    p = build_policy("keypoint", gripper_goal=True, **SMALL_KEYPOINT).eval()
    plain = build_policy("keypoint", gripper_goal=False, **SMALL_KEYPOINT)
    assert p.head[0].in_features == plain.head[0].in_features + 3
    frames, states = _frames(3, seed=15), _states(3, seed=15)
    back = Policy.load(p.save(tmp_path / "gripper_goal.pt", version=1))
    np.testing.assert_array_equal(back.act_batch(frames, states), p.act_batch(frames, states))


def test_what_training_measures_once_per_frame_is_what_the_network_would_measure() -> None:
    """Training measures the gripper goal and the candidate lanes once per frame
    (training.frame_measures) and hands them to forward_members: the same inputs, the same
    controls."""
    torch.manual_seed(0)
    p = build_policy("keypoint", gripper_goal=True, **SMALL_KEYPOINT)
    frames, states = _frames(5, seed=16), _states(5, seed=16)
    pooled = preprocess.pool_binary(preprocess.binarise(frames), p.architecture.pool)
    features = preprocess.state_features(states)
    measures = frame_measures(p, pooled, features)
    x = p.pooled_input(pooled)
    torch.testing.assert_close(measures["gripper_goal"], goal_in_gripper(x, features))
    given, measured = p.forward_members(x, features, **measures), p.forward_members(x, features)
    torch.testing.assert_close(given, measured)
    turns = build_policy("keypoint", turn_candidates=True, **SMALL_KEYPOINT)
    measures = frame_measures(turns, pooled, features)
    assert set(measures) == {"gripper_goal", "lanes"}
    given = turns.forward_members(x, features, **measures)
    torch.testing.assert_close(given, turns.forward_members(x, features))
    assert frame_measures(build_policy("keypoint", gripper_goal=False), pooled, features) == {}
