"""The packed labelled dataset (frames, labels, robot states) and the preprocessing it relies on."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from backend.learning import preprocess
from backend.learning.dataset import LabelledDataset
from backend.sim.limits import BINARY_THRESHOLD, JOINT_LIMITS, STEP_BOUNDS, normalise_control


def _frames(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, 250, 250, 3), dtype=np.uint8)


def _controls(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (n, 4)) * STEP_BOUNDS


def _states(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng([seed, 1])
    lo, hi = JOINT_LIMITS[:3, 0], JOINT_LIMITS[:3, 1]
    return np.column_stack([rng.uniform(lo, hi, (n, 3)), rng.uniform(-np.pi, np.pi, n)])


def test_binarise_is_strictly_above_the_threshold() -> None:
    frame = np.zeros((250, 250, 3), np.uint8)
    frame[0, 0] = (BINARY_THRESHOLD, BINARY_THRESHOLD + 1, 255)
    binary = preprocess.binarise(frame)
    assert binary.dtype == np.bool_ and binary.shape == frame.shape
    assert binary[0, 0].tolist() == [False, True, True]
    assert binary.sum() == 2


def test_binarise_rejects_wrong_shapes_and_dtypes() -> None:
    with pytest.raises(ValueError, match="shape"):
        preprocess.binarise(np.zeros((250, 250), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        preprocess.binarise(np.zeros((250, 250, 3), np.float32))


def test_packing_round_trips_and_costs_23438_bytes_a_frame() -> None:
    binary = preprocess.binarise(_frames(3))
    packed = preprocess.pack_frames(binary)
    assert packed.shape == (3, 23438) and packed.dtype == np.uint8
    assert preprocess.BYTES_PER_FRAME == 23438 == 250 * 250 * 3 // 8 + 1
    assert np.array_equal(preprocess.unpack_frames(packed), binary)
    one = preprocess.pack_frames(binary[0])
    assert one.shape == (23438,) and np.array_equal(preprocess.unpack_frames(one), binary[0])


def test_pack_refuses_non_binary_values() -> None:
    with pytest.raises(ValueError, match="0 and 1"):
        preprocess.pack_frames(_frames(1))
    with pytest.raises(ValueError, match="23438"):
        preprocess.unpack_frames(np.zeros((2, 100), np.uint8))


def test_torch_unpack_matches_numpy_in_nchw_order() -> None:
    binary = preprocess.binarise(_frames(2))
    packed = preprocess.pack_frames(binary)
    x = preprocess.unpack_to_tensor(packed)
    assert x.shape == (2, 3, 250, 250) and x.dtype == torch.float32
    assert torch.equal(x, torch.from_numpy(binary).permute(0, 3, 1, 2).float())
    assert torch.equal(preprocess.frames_to_tensor(_frames(2)), x)


def test_add_stores_normalised_labels_with_tier_rollout_and_t() -> None:
    ds = LabelledDataset()
    frames, controls = _frames(5), _controls(5)
    ds.add(frames, controls, states=_states(5), tier="sim_crowd", rollout_id=7)
    ds.add(frames[:2], controls[:2], states=_states(2, 1), tier="expert", t=np.array([40, 41]))
    assert len(ds) == 7
    assert ds.controls.dtype == np.float32
    np.testing.assert_allclose(ds.controls[:5], normalise_control(controls), rtol=1e-6)
    assert ds.tiers.tolist() == ["sim_crowd"] * 5 + ["expert"] * 2
    assert ds.rollout_ids.tolist() == [7] * 5 + [-1, -1]
    assert ds.ts.tolist() == [0, 1, 2, 3, 4, 40, 41]
    assert np.array_equal(ds.frames(slice(0, 5)), preprocess.binarise(frames))
    assert ds.states.dtype == np.float32 and ds.states.shape == (7, 4)
    np.testing.assert_allclose(ds.states, np.concatenate([_states(5), _states(2, 1)]), rtol=1e-6)


def test_growing_reallocates_geometrically_not_per_add() -> None:
    ds = LabelledDataset()
    frames, controls, states = _frames(1), _controls(1), _states(1)
    buffers = set()
    for _ in range(600):
        ds.add(frames, controls, states=states, tier="analytical")
        buffers.add(ds.packed.__array_interface__["data"][0])
    assert len(ds) == 600
    assert len(buffers) <= 4  # 256 -> 384 -> 576 -> 864 rows


def test_bytes_per_frame_and_the_papers_320k_frames_fit_in_24_gib() -> None:
    ds = LabelledDataset()
    assert ds.bytes_per_frame == 23438
    assert ds.bytes_per_label == 23438 + 16 + 16 + 1 + 8 + 4  # frame, label, state, metadata
    assert 320_000 * ds.bytes_per_label < 7.6e9  # 7.5 GB, a third of a 24 GiB machine
    ds.add(_frames(2), _controls(2), states=_states(2), tier="analytical")
    assert ds.nbytes == 2 * ds.bytes_per_label


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"frames_uint8": np.zeros((2, 250, 250), np.uint8)}, "shape"),
        ({"frames_uint8": np.zeros((2, 250, 250, 3), np.float32)}, "uint8"),
        ({"controls_physical": np.zeros((3, 4))}, r"\(2, 4\)"),
        ({"controls_physical": np.full((2, 4), np.nan)}, "finite"),
        ({"controls_physical": np.tile(STEP_BOUNDS * 1.5, (2, 1))}, "STEP_BOUNDS"),
        ({"tier": "intern"}, "unknown tier"),
        ({"t": np.array([0, -1])}, "time steps"),
        ({"states": np.zeros((3, 4))}, r"states must be 2 finite robot states of shape \(2, 4\)"),
        ({"states": np.zeros((2, 3))}, "states must be"),
        ({"states": np.full((2, 4), np.inf)}, "finite robot states"),
    ],
)
def test_add_rejects_bad_input(kwargs: dict, message: str) -> None:
    args = {
        "frames_uint8": _frames(2),
        "controls_physical": _controls(2),
        "states": _states(2),
        "tier": "analytical",
    }
    args.update(kwargs)
    ds = LabelledDataset()
    with pytest.raises(ValueError, match=message):
        ds.add(args.pop("frames_uint8"), args.pop("controls_physical"), **args)
    assert len(ds) == 0


def test_states_are_required() -> None:
    ds = LabelledDataset()
    with pytest.raises(TypeError, match="states"):
        ds.add(_frames(1), _controls(1), tier="analytical")
    with pytest.raises(TypeError, match="states"):
        ds.add_packed(np.zeros((1, 23438), np.uint8), np.zeros((1, 4), np.float32), tier="crowd")
    assert len(ds) == 0


def test_subset_clear_and_extend() -> None:
    ds = LabelledDataset()
    ds.add(_frames(4), _controls(4), states=_states(4), tier="analytical", rollout_id=1)
    ds.add(
        _frames(3, seed=1),
        _controls(3, seed=1),
        states=_states(3, seed=1),
        tier="sim_expert",
        rollout_id=2,
    )
    experts = ds.subset(ds.tiers == "sim_expert")
    assert len(experts) == 3 and set(experts.tiers) == {"sim_expert"}
    assert np.array_equal(experts.packed, ds.packed[4:])
    assert np.array_equal(experts.states, ds.states[4:])
    assert np.array_equal(experts.ts, [0, 1, 2])
    picked = ds.subset(np.array([0, 6]))
    assert picked.rollout_ids.tolist() == [1, 2]
    assert np.array_equal(picked.states, ds.states[[0, 6]])
    with pytest.raises(ValueError, match="one entry per row"):
        ds.subset(np.ones(3, bool))
    merged = LabelledDataset()
    merged.extend(ds)
    merged.extend(experts)
    assert len(merged) == 10
    assert np.array_equal(merged.states, np.concatenate([ds.states, experts.states]))
    ds.clear()
    assert len(ds) == 0 and ds.packed.shape == (0, 23438)


def test_save_load_round_trip(tmp_path) -> None:
    ds = LabelledDataset()
    ds.add(_frames(3), _controls(3), states=_states(3), tier="crowd", rollout_id=5)
    ds.add(_frames(2, seed=2), _controls(2, seed=2), states=_states(2, 2), tier="analytical")
    path = ds.save(tmp_path / "data" / "ds.npz")
    back = LabelledDataset.load(path)
    assert len(back) == 5
    assert np.array_equal(back.packed, ds.packed)
    assert np.array_equal(back.controls, ds.controls)
    assert back.states.dtype == np.float32 and np.array_equal(back.states, ds.states)
    assert back.tiers.tolist() == ds.tiers.tolist()
    assert np.array_equal(back.rollout_ids, ds.rollout_ids)
    assert np.array_equal(back.ts, ds.ts)
    empty = LabelledDataset.load(LabelledDataset().save(tmp_path / "empty.npz"))
    assert len(empty) == 0
    assert empty.states.shape == (0, 4)
    with pytest.raises(ValueError, match="no dataset file"):
        LabelledDataset.load(tmp_path / "missing.npz")
    # a file of the format before states (version 1) is refused, saying so
    with np.load(path) as data:
        old = {k: data[k] for k in data.files if k != "states"}
    old["format_version"] = np.int64(1)
    np.savez(tmp_path / "old.npz", **old)
    with pytest.raises(ValueError, match="dataset format version 1, expected 2"):
        LabelledDataset.load(tmp_path / "old.npz")


def test_pooled_frames_are_cached_block_counts_that_grow_with_the_rows() -> None:
    ds = LabelledDataset()
    ds.add(_frames(3), _controls(3), states=_states(3), tier="analytical")
    pooled = ds.pooled(4)
    assert pooled.shape == (3, 3, 62, 62) and pooled.dtype == np.uint8
    assert np.array_equal(pooled, preprocess.pool_packed(ds.packed, 4))
    assert np.shares_memory(ds.pooled(4), pooled)  # cached, not pooled again
    ds.add(_frames(2, seed=3), _controls(2), states=_states(2), tier="analytical")
    grown = ds.pooled(4)
    assert len(grown) == 5
    assert np.array_equal(grown, preprocess.pool_packed(ds.packed, 4))
    assert np.array_equal(ds.pooled(2), preprocess.pool_packed(ds.packed, 2))  # per factor
    ds.clear()
    ds.add(_frames(1, seed=4), _controls(1), states=_states(1), tier="analytical")
    assert np.array_equal(ds.pooled(4), preprocess.pool_packed(ds.packed, 4))  # not stale


def test_pooled_frames_of_an_empty_dataset_are_empty() -> None:
    assert LabelledDataset().pooled(4).shape == (0, 3, 62, 62)


def test_state_features_scale_the_joints_and_give_the_tables_sine_and_cosine() -> None:
    lo, hi = JOINT_LIMITS[:3, 0], JOINT_LIMITS[:3, 1]
    states = np.array(
        [
            [*lo, 0.0],
            [*hi, np.pi / 2],
            [*((lo + hi) / 2), np.pi],
            [*((lo + hi) / 2), -np.pi],
        ]
    )
    f = preprocess.state_features(states)
    assert f.shape == (4, preprocess.STATE_FEATURES) == (4, 5) and f.dtype == torch.float32
    expected = torch.tensor(
        [
            [-1.0, -1.0, -1.0, 0.0, 1.0],
            [1.0, 1.0, 1.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, -1.0],
            [0.0, 0.0, 0.0, 0.0, -1.0],  # -pi is pi: the same pose reads alike
        ]
    )
    torch.testing.assert_close(f, expected, atol=1e-6, rtol=0)
    # and back to the joints (the gripper-goal input reads the rotation so)
    np.testing.assert_allclose(preprocess.joints_from_features(f).numpy(), states[:, :3], atol=1e-6)
    assert preprocess.state_features(torch.from_numpy(states)).shape == (4, 5)
    with pytest.raises(ValueError, match=r"states must be \(N, 4\) robot states"):
        preprocess.state_features(np.zeros(4))
    with pytest.raises(ValueError, match=r"got shape \(2, 3\)"):
        preprocess.state_features(np.zeros((2, 3)))


@pytest.mark.parametrize("k", [1, 2, 3, 4, 7])
def test_pool_binary_is_avg_pool2d_times_k_squared(k: int) -> None:
    """Block counts of the binarised frame; avg_pool2d drops the last 250 % k rows alike."""
    binary = preprocess.binarise(_frames(2, seed=k))
    counts = preprocess.pool_binary(binary, k)
    s = 250 // k
    assert counts.shape == (2, 3, s, s) and counts.dtype == np.uint8
    x = torch.from_numpy(binary).permute(0, 3, 1, 2).double()
    expected = F.avg_pool2d(x, k) * k * k if k > 1 else x
    assert np.array_equal(counts, expected.round().to(torch.uint8).numpy())
    assert np.array_equal(preprocess.pool_packed(preprocess.pack_frames(binary), k), counts)
    # 0/1 uint8 frames count as bool ones
    assert np.array_equal(preprocess.pool_binary(binary.astype(np.uint8), k), counts)


def test_pool_binary_counts_a_full_block_and_refuses_bad_input() -> None:
    full = np.ones((1, 250, 250, 3), bool)
    assert (preprocess.pool_binary(full, 15) == 225).all()  # k² = 225 fits a uint8
    with pytest.raises(ValueError, match="pooling factor must be in 1..15"):
        preprocess.pool_binary(full, 16)
    with pytest.raises(ValueError, match="pooling factor"):
        preprocess.pool_binary(full, 0)
    with pytest.raises(ValueError, match="binary frames must be"):
        preprocess.pool_binary(full[0], 2)


def test_bytes_round_trip(tmp_path) -> None:
    ds = LabelledDataset()
    ds.add(_frames(3), _controls(3), states=_states(3), tier="crowd", rollout_id=5)
    data = ds.to_bytes()
    # the bytes are the saved file's format: either reader reads either
    (tmp_path / "ds.npz").write_bytes(data)
    for back in (LabelledDataset.from_bytes(data), LabelledDataset.load(tmp_path / "ds.npz")):
        assert np.array_equal(back.packed, ds.packed)
        assert np.array_equal(back.controls, ds.controls)
        assert np.array_equal(back.states, ds.states)
        assert back.tiers.tolist() == ds.tiers.tolist()
        assert np.array_equal(back.rollout_ids, ds.rollout_ids)
        assert np.array_equal(back.ts, ds.ts)
    saved = LabelledDataset.from_bytes(ds.save(tmp_path / "saved.npz").read_bytes())
    assert np.array_equal(saved.packed, ds.packed)
    assert len(LabelledDataset.from_bytes(LabelledDataset().to_bytes())) == 0
