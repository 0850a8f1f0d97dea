"""The labelled dataset DAgger aggregates: binarised frames packed to bits + normalised labels.

Each row also keeps the robot state the frame was taken at ([rotation, extension, gripper,
turntable], float32): networks that read the arm's state beside the image need it, and the
turntable's angle cannot be read off a single frame exactly.

Memory: a frame costs preprocess.BYTES_PER_FRAME = 23,438 bytes (250*250*3 bits), and a label
with its state and metadata 16 + 16 + 8 + 4 + 1 = 45 bytes more, so the paper's 320,000
labelled frames take 320,000 * 23,483 B = 7.5 GB — within a 24 GiB machine with room for
training (which unpacks only the frames of each batch). Growing reallocates by 1.5x, so the
peak while growing is 2.5x the live size at worst (about 19 GB at 320k); `reserve(n)` up front
avoids even that.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import BinaryIO

import numpy as np

from backend.learning import preprocess
from backend.sim.limits import normalise_control
from backend.supervisors.tiers import TIERS, validate_tier

_TIER_CODES = {tier: i for i, tier in enumerate(TIERS)}
_NO_ROLLOUT = -1
_LABEL_SLACK = 1e-6  # labels a hair outside the bounds (rounding) are clipped, further is an error
_DATASET_FORMAT_VERSION = 2  # 2: per-frame robot states


class LabelledDataset:
    """Frames (packed binarised) with their labels, robot states, tier, roll-out id and step."""

    def __init__(self, capacity: int = 0) -> None:
        self._n = 0
        self._packed = np.empty((0, preprocess.BYTES_PER_FRAME), np.uint8)
        self._controls = np.empty((0, 4), np.float32)
        self._states = np.empty((0, 4), np.float32)
        self._tiers = np.empty(0, np.uint8)
        self._rollouts = np.empty(0, np.int64)
        self._ts = np.empty(0, np.int32)
        self._pooled: dict[int, np.ndarray] = {}  # pooling factor -> pooled frames of rows 0..
        if capacity:
            self.reserve(capacity)

    # -- size and storage ----------------------------------------------------------------------

    def __len__(self) -> int:
        return self._n

    @property
    def bytes_per_frame(self) -> int:
        """Bytes one stored frame costs (23,438: its 187,500 binarised channels as bits)."""
        return preprocess.BYTES_PER_FRAME

    @property
    def bytes_per_label(self) -> int:
        """Bytes one labelled frame costs in all: frame bits + label + tier + roll-out + t."""
        row = (self._controls, self._states, self._tiers, self._rollouts, self._ts)
        return self.bytes_per_frame + sum(
            a.itemsize * (a.shape[1] if a.ndim == 2 else 1) for a in row
        )

    @property
    def nbytes(self) -> int:
        """Bytes held by the live rows."""
        return self._n * self.bytes_per_label

    def reserve(self, capacity: int) -> None:
        """Make room for `capacity` rows without reallocating on each add."""
        if capacity <= len(self._packed):
            return

        def grow(a: np.ndarray) -> np.ndarray:
            new = np.empty((capacity, *a.shape[1:]), a.dtype)
            new[: self._n] = a[: self._n]
            return new

        self._packed = grow(self._packed)
        self._controls = grow(self._controls)
        self._states = grow(self._states)
        self._tiers = grow(self._tiers)
        self._rollouts = grow(self._rollouts)
        self._ts = grow(self._ts)

    def clear(self) -> None:
        """Drop every row (keeps the allocated capacity)."""
        self._n = 0
        self._pooled.clear()

    # -- adding --------------------------------------------------------------------------------

    def add(
        self,
        frames_uint8: np.ndarray,
        controls_physical: np.ndarray,
        *,
        states: np.ndarray,
        tier: str,
        rollout_id: int | None = None,
        t: np.ndarray | None = None,
    ) -> None:
        """Append N frames (N, 250, 250, 3) uint8 with their physical controls (N, 4) from `tier`
        and the robot states (N, 4) they were taken at.

        t: each frame's time step in its roll-out (default 0..N-1 when a rollout_id is given).
        """
        frames = np.asarray(frames_uint8)
        if frames.ndim != 4:
            raise ValueError(f"frames must be (N, 250, 250, 3) uint8, got shape {frames.shape}")
        packed = preprocess.pack_frames(preprocess.binarise(frames))
        self.add_packed(
            packed,
            self.normalised(controls_physical, len(frames)),
            states=states,
            tier=tier,
            rollout_id=rollout_id,
            t=t,
        )

    def add_packed(
        self,
        packed: np.ndarray,
        controls_normalised: np.ndarray,
        *,
        states: np.ndarray,
        tier: str | np.ndarray,
        rollout_id: int | np.ndarray | None = None,
        t: np.ndarray | None = None,
    ) -> None:
        """Append already packed frames with normalised labels (used by merging and subsets)."""
        packed = np.asarray(packed)
        if (
            packed.ndim != 2
            or packed.shape[1] != preprocess.BYTES_PER_FRAME
            or packed.dtype != np.uint8
        ):
            raise ValueError(
                f"packed frames must be (N, {preprocess.BYTES_PER_FRAME}) uint8, "
                f"got {packed.dtype} {packed.shape}"
            )
        n = len(packed)
        controls = np.asarray(controls_normalised, dtype=np.float32)
        if controls.shape != (n, 4):
            raise ValueError(
                f"controls must have shape ({n}, 4) for {n} frames, got {controls.shape}"
            )
        robot_states = np.asarray(states, dtype=np.float32)
        if robot_states.shape != (n, 4) or not np.isfinite(robot_states).all():
            raise ValueError(
                f"states must be {n} finite robot states of shape ({n}, 4), "
                f"got {robot_states.shape}"
            )
        if isinstance(tier, str):
            codes = np.full(n, _TIER_CODES[validate_tier(tier)], np.uint8)
        else:
            codes = np.array(
                [_TIER_CODES[validate_tier(str(x))] for x in np.asarray(tier)], np.uint8
            )
            if codes.shape != (n,):
                raise ValueError(f"tiers must have one entry per frame ({n}), got {codes.shape}")
        if rollout_id is None:
            rollouts = np.full(n, _NO_ROLLOUT, np.int64)
        else:
            rollouts = np.broadcast_to(np.asarray(rollout_id, dtype=np.int64), (n,))
        if t is None:
            steps = (
                np.arange(n, dtype=np.int32)
                if rollout_id is not None and np.ndim(rollout_id) == 0
                else np.zeros(n, np.int32)
            )
        else:
            steps = np.asarray(t)
            if (
                steps.shape != (n,)
                or not np.issubdtype(steps.dtype, np.integer)
                or (steps < 0).any()
            ):
                raise ValueError(
                    f"t must be {n} non-negative integer time steps, "
                    f"got {steps.dtype} {steps.shape}"
                )
        if self._n + n > len(self._packed):
            self.reserve(max(self._n + n, int(len(self._packed) * 1.5), 256))
        end = self._n + n
        self._packed[self._n : end] = packed
        self._controls[self._n : end] = controls
        self._states[self._n : end] = robot_states
        self._tiers[self._n : end] = codes
        self._rollouts[self._n : end] = rollouts
        self._ts[self._n : end] = steps
        self._n = end

    def extend(self, other: LabelledDataset) -> None:
        """Append every row of another dataset."""
        self.add_packed(
            other.packed,
            other.controls,
            states=other.states,
            tier=other.tiers,
            rollout_id=other.rollout_ids,
            t=other.ts,
        )

    @staticmethod
    def normalised(controls_physical: np.ndarray, n: int) -> np.ndarray:
        """Physical controls (n, 4) -> checked labels in [-1, 1] (float32), as add() stores them."""
        controls = np.asarray(controls_physical, dtype=np.float64)
        if controls.shape != (n, 4):
            raise ValueError(
                f"controls must have shape ({n}, 4) for {n} frames, got {controls.shape}"
            )
        if not np.isfinite(controls).all():
            raise ValueError("controls must be finite")
        normalised = normalise_control(controls)
        worst = float(np.abs(normalised).max(initial=0.0))
        if worst > 1.0 + _LABEL_SLACK:
            raise ValueError(
                f"controls exceed limits.STEP_BOUNDS (|normalised| up to {worst:.4f}); "
                "clip them first"
            )
        return np.clip(normalised, -1.0, 1.0).astype(np.float32)

    # -- reading -------------------------------------------------------------------------------

    @property
    def packed(self) -> np.ndarray:
        """(N, 23438) uint8 packed binarised frames (a view: do not write)."""
        return self._packed[: self._n]

    @property
    def controls(self) -> np.ndarray:
        """(N, 4) float32 labels normalised to [-1, 1] (limits.normalise_control)."""
        return self._controls[: self._n]

    @property
    def states(self) -> np.ndarray:
        """(N, 4) float32 robot state of each frame, physical units (limits.CONTROL_NAMES)."""
        return self._states[: self._n]

    @property
    def tiers(self) -> np.ndarray:
        """(N,) tier name of each label."""
        return np.asarray(TIERS, dtype=object)[self._tiers[: self._n]]

    @property
    def rollout_ids(self) -> np.ndarray:
        """(N,) int64 roll-out id of each frame, -1 where none was given."""
        return self._rollouts[: self._n]

    @property
    def ts(self) -> np.ndarray:
        """(N,) int32 time step of each frame in its roll-out."""
        return self._ts[: self._n]

    def pooled(self, k: int) -> np.ndarray:
        """(N, 3, 250 // k, 250 // k) uint8 counts of each frame's k x k blocks (cached).

        A network that average-pools its input first reads these instead of unpacking 187,500
        bits a frame every batch; rows are only ever appended, so the cache grows with them.
        """
        side = preprocess.IMAGE_SIZE // k
        have = self._pooled.get(k, np.empty((0, 3, side, side), np.uint8))
        if len(have) < self._n:
            have = np.concatenate([have, preprocess.pool_packed(self.packed[len(have) :], k)])
            self._pooled[k] = have
        return have[: self._n]

    def frames(self, index: np.ndarray | slice | None = None) -> np.ndarray:
        """Binarised frames (k, 250, 250, 3) bool of the selected rows (all when None)."""
        rows = self.packed if index is None else self.packed[index]
        return preprocess.unpack_frames(rows)

    def subset(self, mask: np.ndarray) -> LabelledDataset:
        """A new dataset of the rows a boolean mask (length N) or an index array selects."""
        mask = np.asarray(mask)
        if mask.dtype == np.bool_ and mask.shape != (self._n,):
            raise ValueError(
                f"mask must have one entry per row ({self._n}), got shape {mask.shape}"
            )
        if mask.dtype != np.bool_ and not np.issubdtype(mask.dtype, np.integer):
            raise ValueError(f"subset takes a boolean mask or integer indices, got {mask.dtype}")
        out = LabelledDataset()
        if mask.size:
            out.add_packed(
                self.packed[mask],
                self.controls[mask],
                states=self.states[mask],
                tier=self.tiers[mask],
                rollout_id=self.rollout_ids[mask],
                t=self.ts[mask],
            )
        return out

    # -- persistence ---------------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Write the dataset to an .npz file (to_bytes()'s format), replacing it whole."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        with tmp.open("wb") as file:
            self._write_npz(file)
        tmp.replace(path)  # readers never see a half-written dataset
        return path

    def to_bytes(self) -> bytes:
        """The dataset's .npz file as bytes (what save() writes), e.g. for a blob store."""
        buffer = io.BytesIO()
        self._write_npz(buffer)
        return buffer.getvalue()

    def _write_npz(self, file: BinaryIO) -> None:
        # Uncompressed: packed bits do not compress much.
        np.savez(
            file,
            format_version=np.int64(_DATASET_FORMAT_VERSION),
            packed=self.packed,
            controls=self.controls,
            states=self.states,
            tier_names=np.asarray(TIERS),
            tier_codes=self._tiers[: self._n],
            rollout_ids=self.rollout_ids,
            ts=self.ts,
        )

    @classmethod
    def load(cls, path: str | Path) -> LabelledDataset:
        """Read a dataset written by save()."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"no dataset file at {path}")
        return cls._read_npz(path, str(path))

    @classmethod
    def from_bytes(cls, data: bytes) -> LabelledDataset:
        """Read a dataset from to_bytes()'s (or a saved file's) bytes."""
        return cls._read_npz(io.BytesIO(data), "the dataset")

    @classmethod
    def _read_npz(cls, file: str | Path | BinaryIO, name: str) -> LabelledDataset:
        with np.load(file, allow_pickle=False) as data:
            version = int(data["format_version"]) if "format_version" in data else None
            if version != _DATASET_FORMAT_VERSION:
                raise ValueError(
                    f"{name} has dataset format version {version}, "
                    f"expected {_DATASET_FORMAT_VERSION}"
                )
            names = [str(x) for x in data["tier_names"]]
            tiers = np.asarray(names, dtype=object)[data["tier_codes"]]
            out = cls(capacity=len(data["packed"]))
            if len(data["packed"]):
                out.add_packed(
                    data["packed"],
                    data["controls"],
                    states=data["states"],
                    tier=tiers,
                    rollout_id=data["rollout_ids"],
                    t=data["ts"],
                )
        return out
