"""Frames -> the policy's input: binarise each channel, pack to bits to store, unpack to train.

A frame is a (250, 250, 3) uint8 RGB image (limits.IMAGE_SIZE). The policy sees each channel
binarised: a pixel channel is 1 where its value is strictly greater than limits.BINARY_THRESHOLD
(125), else 0 — so 125 itself is 0 and 126 is 1. The rule is defined here once; the analytical
supervisor's template matching and the dataset use the same function.

Packed frames keep the frame's own (row, column, channel) order, so unpacking yields a
channels-last array that the network reads without a transpose copy.
"""

from __future__ import annotations

import numpy as np
import torch

from backend.sim.limits import BINARY_THRESHOLD, IMAGE_SIZE, JOINT_LIMITS

FRAME_SHAPE: tuple[int, int, int] = (IMAGE_SIZE, IMAGE_SIZE, 3)
BITS_PER_FRAME: int = IMAGE_SIZE * IMAGE_SIZE * 3  # 187,500
BYTES_PER_FRAME: int = (BITS_PER_FRAME + 7) // 8  # 23,438: one packed frame

# Bit weights of np.packbits' default big-endian bit order, for the torch unpacker.
_BIT_SHIFTS = torch.arange(7, -1, -1, dtype=torch.uint8)


def _check_frames(frames: np.ndarray, name: str = "frames") -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim < 3 or frames.shape[-3:] != FRAME_SHAPE:
        raise ValueError(
            f"{name} must have shape (..., {IMAGE_SIZE}, {IMAGE_SIZE}, 3), got {frames.shape}"
        )
    return frames


def binarise(frames: np.ndarray) -> np.ndarray:
    """(..., 250, 250, 3) uint8 frames -> bool array of the same shape: channel > 125."""
    frames = _check_frames(frames)
    if frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8, got {frames.dtype}")
    return frames > BINARY_THRESHOLD


def pack_frames(binary: np.ndarray) -> np.ndarray:
    """(..., 250, 250, 3) binary frames -> (..., 23438) uint8, eight pixel channels a byte."""
    binary = _check_frames(binary, "binary frames")
    if binary.dtype != np.bool_:
        if not np.isin(binary, (0, 1)).all():
            raise ValueError("binary frames must hold only 0 and 1 (binarise the frames first)")
        binary = binary.astype(np.bool_)
    lead = binary.shape[:-3]
    return np.packbits(binary.reshape(*lead, BITS_PER_FRAME), axis=-1)


def _check_packed(packed: np.ndarray) -> np.ndarray:
    packed = np.asarray(packed)
    if packed.dtype != np.uint8 or packed.ndim < 1 or packed.shape[-1] != BYTES_PER_FRAME:
        raise ValueError(
            f"packed frames must be uint8 with last dimension {BYTES_PER_FRAME}, "
            f"got {packed.dtype} {packed.shape}"
        )
    return packed


def unpack_frames(packed: np.ndarray) -> np.ndarray:
    """(..., 23438) packed frames -> (..., 250, 250, 3) bool frames (inverse of pack_frames)."""
    packed = _check_packed(packed)
    lead = packed.shape[:-1]
    bits = np.unpackbits(packed, axis=-1, count=BITS_PER_FRAME)
    return bits.view(np.bool_).reshape(*lead, *FRAME_SHAPE)


def unpack_to_tensor(
    packed: np.ndarray | torch.Tensor, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """(N, 23438) packed frames -> (N, 3, 250, 250) 0/1 tensor of `dtype`, channels-last in memory.

    Unpacks with torch (both cores, straight into the training dtype) instead of np.unpackbits +
    astype, which matters when a batch of 200 frames is unpacked every iteration.
    """
    if isinstance(packed, np.ndarray):
        packed = torch.from_numpy(_check_packed(packed))
    if packed.dtype != torch.uint8 or packed.ndim != 2 or packed.shape[1] != BYTES_PER_FRAME:
        raise ValueError(
            f"packed frames must be (N, {BYTES_PER_FRAME}) uint8, "
            f"got {packed.dtype} {tuple(packed.shape)}"
        )
    n = packed.shape[0]
    bits = (packed.unsqueeze(-1) >> _BIT_SHIFTS) & 1
    flat = bits.reshape(n, -1)[:, :BITS_PER_FRAME].to(dtype)
    return flat.view(n, *FRAME_SHAPE).permute(0, 3, 1, 2)


def frames_to_tensor(frames: np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(N, 250, 250, 3) uint8 frames (or one frame) -> (N, 3, 250, 250) binarised 0/1 tensor."""
    frames = _check_frames(frames)
    if frames.ndim == 3:
        frames = frames[None]
    binary = torch.from_numpy(np.ascontiguousarray(binarise(frames)))
    return binary.reshape(-1, *FRAME_SHAPE).to(dtype).permute(0, 3, 1, 2)


STATE_FEATURES: int = 5  # rotation, extension, gripper scaled to [-1, 1]; sin and cos of the table


def state_features(states: np.ndarray | torch.Tensor) -> torch.Tensor:
    """(N, 4) robot states (physical units) -> (N, 5) float32 network inputs.

    Rotation, extension and gripper are scaled to [-1, 1] over their joint limits; the
    turntable's angle goes in as its sine and cosine, so ±π (the same pose) read alike.
    """
    s = torch.as_tensor(np.asarray(states, dtype=np.float32))
    if s.ndim != 2 or s.shape[1] != 4:
        raise ValueError(f"states must be (N, 4) robot states, got shape {tuple(s.shape)}")
    lo, hi = _JOINT_LO, _JOINT_HI
    scaled = (s[:, :3] - (lo + hi) / 2) / ((hi - lo) / 2)
    return torch.cat([scaled, torch.sin(s[:, 3:]), torch.cos(s[:, 3:])], dim=1)


_JOINT_LO = torch.tensor(JOINT_LIMITS[:3, 0], dtype=torch.float32)
_JOINT_HI = torch.tensor(JOINT_LIMITS[:3, 1], dtype=torch.float32)


def joints_from_features(features: torch.Tensor) -> torch.Tensor:
    """(N, 5) state_features -> (N, 3) rotation, extension and gripper in physical units (the
    inverse of their scaling there), in the features' dtype."""
    lo, hi = _JOINT_LO.to(features.dtype), _JOINT_HI.to(features.dtype)
    return features[:, :3] * ((hi - lo) / 2) + (lo + hi) / 2


def pool_binary(binary: np.ndarray, k: int) -> np.ndarray:
    """(N, 250, 250, 3) 0/1 frames -> (N, 3, s, s) uint8 counts of 1s in each k x k block.

    s = 250 // k (the last 250 % k rows and columns are dropped, as avg_pool2d drops them).
    Dividing by k² gives avg_pool2d of the 0/1 frame; the counts are kept as uint8 so that a
    dataset can cache its pooled frames (11.5 kB a frame at k = 4, half a packed frame).
    """
    b = np.asarray(binary)
    if b.ndim != 4 or b.shape[1:] != FRAME_SHAPE:
        raise ValueError(f"binary frames must be (N, {IMAGE_SIZE}, {IMAGE_SIZE}, 3), got {b.shape}")
    if not 1 <= k <= 15:  # a uint8 count holds k² ones only up to k = 15
        raise ValueError(f"pooling factor must be in 1..15, got {k}")
    b = b.view(np.uint8) if b.dtype == np.bool_ else b.astype(np.uint8, copy=False)
    n, s = len(b), IMAGE_SIZE // k
    m = s * k
    # Adding k strided slices is several times faster than numpy's sum over a reshaped axis.
    cols = b[:, :m, :m].reshape(n, m, s, k, 3)
    acc = cols[:, :, :, 0].copy()
    for j in range(1, k):
        acc += cols[:, :, :, j]
    rows = acc.reshape(n, s, k, s, 3)
    out = rows[:, :, 0].copy()
    for j in range(1, k):
        out += rows[:, :, j]
    return np.ascontiguousarray(out.transpose(0, 3, 1, 2))


def pool_packed(packed: np.ndarray, k: int) -> np.ndarray:
    """(N, 23438) packed frames -> pool_binary of the unpacked frames."""
    packed = _check_packed(packed)
    bits = np.unpackbits(packed, axis=-1, count=BITS_PER_FRAME)
    return pool_binary(bits.reshape(len(packed), *FRAME_SHAPE), k)
