"""A faster CPU evaluation of the policy network: the same function, same parameters.

Why it is fast (measured on the 2-core Sapphire Rapids box, see benchmarks/train.py):

1. **Space-to-depth.** A stride-1 11x11 convolution on 3 channels is a poor fit for the matrix
   units (oneDNN's weight-gradient kernel ran at a quarter of its forward speed). Folding each
   r x r block of pixels into channels turns it into an exactly equivalent convolution with
   3r² input channels, 5r² output channels and a ceil-sized kernel whose extra taps are zero
   (for r = 2: 12 -> 20 channels, 6x6 kernel on 125x125 -> 120x120). The big kernel is built
   from the true 5x3x11x11 kernel by a gather, and its gradient is folded back by a
   scatter-add, so the parameters and their gradient are those of the 11x11 layer.
2. **bfloat16 on AMX.** The input is 0/1, exact in bfloat16; weights and activations are
   rounded to bfloat16 for the matrix products (accumulated in float32 by the hardware), while
   the master weights and the optimizer stay float32 (standard mixed precision). oneDNN runs
   these kernels only with AVX-512 (BW/VL/DQ) or AVX-NE-CONVERT (fastest with AMX-BF16); on
   an AVX2-only CPU it raises instead. `available()` asks torch and tries the bf16 convolution
   once; where it says no, or the setting LADDER_PORTABLE=1 forces it, callers take the portable
   float32 module instead. The choice is made up front (`supports`): nothing here catches a
   kernel's failure and retries on the portable path.
3. **No input gradient**, one weight layout per layer: the first fully connected layer's weight
   is kept with its columns in the space-to-depth feature order, so no activation transposes.
4. **One frame by background subtraction** (FrameDelta, used by PaperPolicy.act): fc1 reads only
   the weights of the ~20% of features that differ from the static scene's, as int8 rows;
   a batch (act_batch, training's predict) streams all of fc1 once through oneDNN's packed
   bf16 linear instead.

The reference is policy.PaperPolicy.forward (nn.Conv2d/nn.Linear, float32); tests check forward and
gradients agree to bfloat16 tolerance and benchmarks/train.py shows the loss curves agree.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from backend.learning import preprocess
from backend.learning.architecture import PaperArchitecture
from backend.sim import render

# A policy.PaperPolicy (conv, fc1, fc2 and its PaperArchitecture). This module reads the network
# but does not import it: the network calls this module (PaperPolicy.act_normalised).
PaperNet = torch.nn.Module

COMPUTE_DTYPE = torch.bfloat16
_BF16_ONE = np.uint16(0x3F80)  # the bit pattern of 1.0 in bfloat16
_FACTORS = (2, 3, 4, 5)  # space-to-depth factors tried, smallest first (least zero-tap waste)


@dataclass(frozen=True)
class SpaceToDepth:
    """How the conv layer of an architecture is folded: factor r, taps, padded input size."""

    r: int
    taps: int  # kernel side after folding
    out_side: int  # conv output side / r
    in_side: int  # folded input side (input padded to r * in_side)
    kernel: int
    conv_channels: int
    in_channels: int

    @classmethod
    def for_architecture(cls, a: PaperArchitecture) -> SpaceToDepth | None:
        """The folding for `a`, or None when the fast path does not apply (stride > 1)."""
        if a.stride != 1:
            return None
        n = a.conv_out
        r = next((f for f in _FACTORS if n % f == 0), 1)
        taps = (r - 1 + a.kernel - 1) // r + 1
        out_side = n // r
        return cls(r, taps, out_side, out_side + taps - 1, a.kernel, a.conv_channels, a.in_channels)

    @property
    def pad(self) -> int:
        return self.r * self.in_side - (self.out_side * self.r + self.kernel - 1)

    def kernel_index(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat index into the true kernel for each folded tap, and which taps are real."""
        r, t, k = self.r, self.taps, self.kernel
        o = torch.arange(self.conv_channels).view(-1, 1, 1, 1, 1, 1, 1, 1)
        py = torch.arange(r).view(1, -1, 1, 1, 1, 1, 1, 1)
        px = torch.arange(r).view(1, 1, -1, 1, 1, 1, 1, 1)
        qy = torch.arange(r).view(1, 1, 1, -1, 1, 1, 1, 1)
        qx = torch.arange(r).view(1, 1, 1, 1, -1, 1, 1, 1)
        c = torch.arange(self.in_channels).view(1, 1, 1, 1, 1, -1, 1, 1)
        ty = torch.arange(t).view(1, 1, 1, 1, 1, 1, -1, 1)
        tx = torch.arange(t).view(1, 1, 1, 1, 1, 1, 1, -1)
        # Output pixel r*Y+py reads input row r*Y+py+ky = r*(Y+ty)+qy, so ky = r*ty+qy-py.
        ky = r * ty + qy - py
        kx = r * tx + qx - px
        valid = (ky >= 0) & (ky < k) & (kx >= 0) & (kx < k)
        flat = ((o * self.in_channels + c) * k + ky.clamp(0, k - 1)) * k + kx.clamp(0, k - 1)
        shape = (self.conv_channels * r * r, r * r * self.in_channels, t, t)
        full = torch.broadcast_shapes(flat.shape, valid.shape)
        return flat.expand(full).reshape(shape), valid.expand(full).reshape(shape)

    def fold_input(self, hwc: torch.Tensor) -> torch.Tensor:
        """(N, 250, 250, 3) 0/1 frames -> (N, 3r², in_side, in_side) bf16, channels-last."""
        n = hwc.shape[0]
        if self.pad:
            hwc = F.pad(hwc, (0, 0, 0, self.pad, 0, self.pad))
        s, r = self.in_side, self.r
        folded = hwc.reshape(n, s, r, s, r, self.in_channels).permute(0, 1, 3, 2, 4, 5)
        out = torch.empty((n, s, s, r, r, self.in_channels), dtype=COMPUTE_DTYPE)
        out.copy_(folded)
        return out.view(n, s, s, r * r * self.in_channels).permute(0, 3, 1, 2)

    def fold_packed(self, packed: np.ndarray) -> torch.Tensor:
        """(N, 23438) packed frames -> the folded bf16 input, as fold_input(unpacked frames).

        numpy's unpackbits is ~10x torch's shift-and-mask here, and 0/1 becomes bf16 by
        multiplying the uint8 by bf16's bit pattern of 1.0 (0x3F80) during the fold's copy.
        """
        bits = np.unpackbits(packed, axis=-1, count=preprocess.BITS_PER_FRAME)
        return self.fold_binary(bits.reshape(len(packed), *preprocess.FRAME_SHAPE))

    def fold_binary(self, hwc: np.ndarray) -> torch.Tensor:
        """(N, 250, 250, 3) 0/1 (bool or uint8) frames -> the folded bf16 input, as fold_input.

        numpy's strided copy is ~2x torch's for this permutation of one frame.
        """
        if self.pad:
            hwc = np.pad(hwc, ((0, 0), (0, self.pad), (0, self.pad), (0, 0)))
        return self.fold_region(hwc)

    def fold_region(self, hwc: np.ndarray) -> torch.Tensor:
        """(N, r*h, r*w, 3) 0/1 pixels (a padded frame or a crop of one) -> (N, 3r², h, w) bf16."""
        n, rows, cols, c = hwc.shape
        r = self.r
        hwc = hwc.view(np.uint8) if hwc.dtype == np.bool_ else hwc
        folded = hwc.reshape(n, rows // r, r, cols // r, r, c).transpose(0, 1, 3, 2, 4, 5)
        out = np.empty(folded.shape, np.uint16)
        np.multiply(folded, _BF16_ONE, out=out, dtype=np.uint16)
        x = torch.from_numpy(out).view(COMPUTE_DTYPE)
        return x.view(n, rows // r, cols // r, r * r * c).permute(0, 3, 1, 2)

    def feature_permutation(self, weight: torch.Tensor) -> torch.Tensor:
        """fc1 weight (h, C*n*n) in torch's (c, y, x) order -> folded (Y, X, c, py, px) order."""
        h, r, s = weight.shape[0], self.r, self.out_side
        w = weight.view(h, self.conv_channels, s, r, s, r)
        return w.permute(0, 2, 4, 1, 3, 5).reshape(h, -1)

    def feature_unpermutation(self, weight: torch.Tensor) -> torch.Tensor:
        """Inverse of feature_permutation."""
        h, r, s = weight.shape[0], self.r, self.out_side
        w = weight.view(h, s, s, self.conv_channels, r, r)
        return w.permute(0, 3, 1, 4, 2, 5).reshape(h, -1)


class FastNet:
    """bf16 working copies of a policy's weights in the folded layout, with forward/backward.

    Master parameters stay float32: the conv/fc2 ones are the policy's own tensors, fc1's is
    `fc1_weight` (float32, folded feature order), which training optimises in place and writes
    back to the policy with `write_back()`.
    """

    def __init__(self, policy: PaperNet, *, own_fc1: bool) -> None:
        layout = SpaceToDepth.for_architecture(policy.architecture)
        if layout is None:
            raise ValueError("the fast path needs a stride-1 convolution")
        self.policy = policy
        self.layout = layout
        index, valid = layout.kernel_index()
        self._index, self._valid = index, valid
        self._flat_index = index[valid]
        with torch.no_grad():
            folded = layout.feature_permutation(policy.fc1.weight.detach())  # a copy
        # Inference needs only the bf16 copy; training keeps the float32 master as well.
        self.fc1_weight: torch.Tensor | None = torch.nn.Parameter(folded) if own_fc1 else None
        self._w1_bf16 = folded.to(COMPUTE_DTYPE)
        # A batch streams all 74 MB of fc1; oneDNN's pre-packed weight is ~2x faster than a plain
        # mm for a few frames (which re-packs it on every call).
        self._w1_packed: torch.Tensor | None = None
        if not own_fc1 and torch.backends.mkldnn.is_available():
            try:
                self._w1_packed = torch.ops.mkldnn._reorder_linear_weight(self._w1_bf16, 1)
            except RuntimeError:  # no bf16 linear on this CPU: the plain mm still works
                self._w1_packed = None
        # Single frames use a row table of fc1 (FrameDelta), built on the first one.
        self._delta: FrameDelta | None = None
        self.refresh()

    def refresh(self) -> None:
        """Recast the bf16 working weights from the float32 masters (after each step)."""
        p = self.policy
        with torch.no_grad():
            big = p.conv.weight.detach().flatten()[self._index] * self._valid
            self._wconv = big.to(COMPUTE_DTYPE)
            self._bconv = p.conv.bias.detach().repeat_interleave(self.layout.r**2).to(COMPUTE_DTYPE)
            if self.fc1_weight is not None:
                self._w1_bf16.copy_(self.fc1_weight)

    def write_back(self) -> None:
        """Copy the folded fc1 master weight back into the policy's nn.Linear."""
        if self.fc1_weight is None:
            raise ValueError("this FastNet does not own an fc1 master weight (inference only)")
        with torch.no_grad():
            self.policy.fc1.weight.copy_(self.layout.feature_unpermutation(self.fc1_weight))

    def forward(self, hwc: torch.Tensor, *, keep: bool = False) -> torch.Tensor:
        """(N, 250, 250, 3) 0/1 frames -> (N, 4) normalised controls (float32)."""
        return self.forward_folded(self.layout.fold_input(hwc), keep=keep)

    def forward_packed(self, packed: np.ndarray, *, keep: bool = False) -> torch.Tensor:
        """(N, 23438) packed frames -> (N, 4) normalised controls (float32)."""
        return self.forward_folded(self.layout.fold_packed(packed), keep=keep)

    def _conv_relu(self, x: torch.Tensor) -> torch.Tensor:
        """Folded input -> (N, 5r², s, s) channels-last bf16 features after ReLU.

        conv + bias + ReLU in one oneDNN primitive: one pass over the 288,000 activations.
        """
        return torch.ops.mkldnn._convolution_pointwise(
            x, self._wconv, self._bconv, [0, 0], [1, 1], [1, 1], 1, "relu", [], ""
        )

    def forward_folded(self, x: torch.Tensor, *, keep: bool = False) -> torch.Tensor:
        """Folded bf16 input (from fold_input/fold_packed) -> (N, 4) normalised controls."""
        a4 = self._conv_relu(x)
        a = a4.permute(0, 2, 3, 1).reshape(len(x), -1)  # a view in the folded feature order
        if self._w1_packed is not None and not keep:
            h = torch.ops.mkldnn._linear_pointwise(a, self._w1_packed, None, "none", [], "")
        else:
            h = torch.mm(self._w1_bf16, a.t()).t()
        h = h.float() + self.policy.fc1.bias
        h1, out = self._head(h)
        if keep:
            self._saved = (x, a4, a, h, h1, out)
        return out

    def _head(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """fc1's pre-activation (N, hidden) float32 -> (ReLU of it, the tanh output)."""
        p = self.policy
        h1 = torch.relu(h)
        return h1, torch.tanh(F.linear(h1, p.fc2.weight, p.fc2.bias))

    def forward_frame(self, binary: np.ndarray) -> torch.Tensor:
        """One (250, 250, 3) 0/1 frame -> (1, 4) normalised controls by background subtraction
        (FrameDelta): reads only the rows of fc1 whose features differ from the background's."""
        return self._head(self.frame_delta().fc1(binary))[1]

    def frame_delta(self) -> FrameDelta:
        """The single-frame path's tables for these weights (built on first use, ~0.5 s)."""
        if self._delta is None:
            self._delta = FrameDelta(self)
        return self._delta

    def backward(self, grad_out: torch.Tensor) -> None:
        """Gradients of the last forward(keep=True) w.r.t. the float32 masters, into .grad.

        grad_out: dLoss/d(output), (N, 4) float32. fc1's gradient goes to fc1_weight.grad in
        the folded order; everything else to the policy's own parameters.
        """
        p = self.policy
        x, a4, a, h, h1, out = self._saved
        del self._saved
        d_pre2 = grad_out * (1 - out * out)
        _set_grad(p.fc2.weight, d_pre2.t() @ h1)
        _set_grad(p.fc2.bias, d_pre2.sum(0))
        d_h = (d_pre2 @ p.fc2.weight) * (h > 0)
        _set_grad(p.fc1.bias, d_h.sum(0))
        d_h16 = d_h.to(COMPUTE_DTYPE)
        _set_grad(self.fc1_weight, torch.mm(d_h16.t(), a))
        d_a = torch.mm(d_h16, self._w1_bf16)  # (N, features) in the folded order
        n, c, s, _ = a4.shape
        # ReLU's backward in one pass (relu(z) > 0 exactly where z > 0).
        g = torch.ops.aten.threshold_backward(d_a.view(n, s, s, c).permute(0, 3, 1, 2), a4, 0)
        _, d_big, d_bias = torch.ops.aten.convolution_backward(
            g,
            x,
            self._wconv,
            [g.shape[1]],
            [1, 1],
            [0, 0],
            [1, 1],
            False,
            [0, 0],
            1,
            [False, True, True],
        )
        d_conv = torch.zeros(p.conv.weight.numel(), dtype=torch.float32)
        d_conv.index_add_(0, self._flat_index, d_big.float()[self._valid])
        _set_grad(p.conv.weight, d_conv.view_as(p.conv.weight))
        _set_grad(p.conv.bias, d_bias.float().view(-1, self.layout.r**2).sum(1))


class FrameDelta:
    """fc1's pre-activation for one frame, reading only the weights of what is not background.

    fc1 is linear, so W f + b = (W f_bg + b) + W (f - f_bg) for the features f_bg of any fixed
    frame. With f_bg those of the static scene (background_frame()), f - f_bg is zero wherever
    no object, goal or arm pixel lies within the kernel's reach: about 80% of the positions
    on simulator frames with 8 objects. W f_bg + b is computed once per weight version (this
    object lives in the FastNet that _inference_net caches per weight key), and per frame
    only the rows of W for the features that differ are gathered: ~55k of 288k.

    Exactness: the identity holds for any f_bg, so camera noise or an arm that covers much of
    the image only makes the difference less sparse. The conv is computed only over the
    bounding box of the pixels that differ from the background (half the frame, typically);
    outside it every 11x11 window sees background only, so f = f_bg there.

    The gathered rows are int8 with a float scale and offset per row (FBGEMM's fused
    embedding-bag), half the bytes of bf16: quantisation error <= 1/510 of a row's range per
    weight, of the order of the bf16 rounding of the conv features (tests bound the total).
    Where that kernel is missing the rows stay bf16.
    """

    def __init__(self, net: FastNet) -> None:
        self.net = net
        layout = net.layout
        self.block = layout.conv_channels * layout.r**2  # features per folded position
        self._background = preprocess.binarise(background_frame())
        f_bg = net._conv_relu(layout.fold_binary(self._background[None]))
        f_bg = f_bg.permute(0, 2, 3, 1).contiguous()  # (1, s, s, block) = the feature order
        self._f_bg = f_bg.view(torch.int16).numpy()[0]  # bit patterns, for exact comparison
        self._f_bg32 = f_bg.float().numpy()[0]
        flat_bg = f_bg.view(-1).float()
        # From the float32 master (in the folded order), so that W f_bg + b has no bf16 error.
        with torch.no_grad():
            w = layout.feature_permutation(net.policy.fc1.weight.detach())
            h_bg = net.policy.fc1.bias.detach().clone()
        self._int8 = _has_int8_embedding_bag()
        tables = []
        chunk = 1 << 15  # rows built in slices: a transposed float32 copy of W is 147 MB
        for s in range(0, w.shape[1], chunk):
            h_bg += w[:, s : s + chunk] @ flat_bg[s : s + chunk]
            rows = w[:, s : s + chunk].t().contiguous()
            if self._int8:
                tables.append(torch.ops.quantized.embedding_bag_byte_prepack(rows))
            else:
                tables.append(rows.to(COMPUTE_DTYPE))
        self._h_bg = h_bg
        self._rows = torch.cat(tables)

    def changed_window(self, binary: np.ndarray) -> tuple[int, int, int, int] | None:
        """Folded output rows [y0, y1) and columns [x0, x1) that include every position whose
        window sees a pixel unlike the background's; None when there is none."""
        side = binary.shape[0]
        ne = (binary != self._background).view(np.uint8).reshape(side, -1)
        rows = np.flatnonzero(ne.max(axis=1))  # max of uint8 is a SIMD reduction, any() is not
        if not len(rows):
            return None
        cols = np.flatnonzero(ne.max(axis=0).reshape(side, -1).max(axis=1))
        layout = self.net.layout
        k, r, n = layout.kernel, layout.r, layout.out_side
        # output pixel y reads input rows y .. y+k-1: changed rows a..b reach outputs a-k+1..b
        y0, y1 = max(rows[0] - k + 1, 0) // r, min(rows[-1] // r + 1, n)
        x0, x1 = max(cols[0] - k + 1, 0) // r, min(cols[-1] // r + 1, n)
        # Sizes rounded up to a multiple of _CROP_STEP: each new shape costs oneDNN a new
        # convolution primitive (a JIT compile), so keep the number of shapes small.
        y0, y1 = _widen(y0, y1, n)
        x0, x1 = _widen(x0, x1, n)
        return y0, y1, x0, x1

    def changed_features(self, binary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One (250, 250, 3) 0/1 frame -> (indices of the features unlike the background's in
        the folded order (int32), their f - f_bg (float32))."""
        window = self.changed_window(binary)
        if window is None:
            return np.empty(0, np.int32), np.empty(0, np.float32)
        y0, y1, x0, x1 = window
        layout, block = self.net.layout, self.block
        r, t = layout.r, layout.taps
        if layout.pad:
            binary = np.pad(binary, ((0, layout.pad), (0, layout.pad), (0, 0)))
        crop = binary[r * y0 : r * (y1 + t - 1), r * x0 : r * (x1 + t - 1)]
        f = self.net._conv_relu(layout.fold_region(crop[None]))
        f = f.permute(0, 2, 3, 1).contiguous()[0]  # (y1 - y0, x1 - x0, block)
        bits = f.view(torch.int16).numpy()
        # f and f_bg come from the same kernel and the same pixels wherever the window sees
        # only background, so their bit patterns are equal there: compare them exactly, with
        # the background's crop in place (a flattened copy would cost as much as the compare).
        k = np.flatnonzero(bits != self._f_bg[y0:y1, x0:x1]).astype(np.int32)  # crop order
        # crop index -> frame index: skip the columns left and right of the crop on each row
        width, full = (x1 - x0) * block, layout.out_side * block
        index = (k // width) * np.int32(full - width)
        index += k
        index += y0 * full + x0 * block
        # bf16 -> float32 is a 16-bit shift of the bit pattern
        values = (bits.reshape(-1)[k].astype(np.int32) << 16).view(np.float32)
        values -= self._f_bg32.reshape(-1)[index]
        return index, values

    def fc1(self, binary: np.ndarray) -> torch.Tensor:
        """One (250, 250, 3) 0/1 frame -> (1, hidden) float32 pre-activation of fc1 (W f + b)."""
        index, values = self.changed_features(binary)
        if not len(index):
            return self._h_bg[None].clone()
        index, weights = torch.from_numpy(index), torch.from_numpy(values)
        # The fused kernels run one bag a thread: split the sum into a bag per thread.
        bags = max(1, min(torch.get_num_threads(), len(index) // 4096))
        offsets = torch.from_numpy(np.arange(bags, dtype=np.int32) * (len(index) // bags))
        if self._int8:
            delta = torch.ops.quantized.embedding_bag_byte_rowwise_offsets(
                self._rows, index, offsets, False, 0, False, weights, None, False
            )
        else:
            delta = F.embedding_bag(
                index.long(),
                self._rows,
                offsets.long(),
                mode="sum",
                per_sample_weights=weights.to(COMPUTE_DTYPE),
            ).float()
        return self._h_bg + delta.sum(0, keepdim=True)


def _has_int8_embedding_bag() -> bool:
    """Whether this torch build has FBGEMM's int8 row-wise embedding-bag (x86 builds do)."""
    try:
        torch.ops.quantized.embedding_bag_byte_prepack(torch.zeros(1, 8))
    except (RuntimeError, AttributeError):
        return False
    return True


_CROP_STEP = 16  # folded rows/columns (32 pixels for r = 2)


def _widen(lo: int, hi: int, n: int) -> tuple[int, int]:
    """[lo, hi) grown to a multiple of _CROP_STEP (or to n), staying inside [0, n)."""
    size = min(-(-(hi - lo) // _CROP_STEP) * _CROP_STEP, n)
    lo = min(lo, n - size)
    return lo, lo + size


def background_frame() -> np.ndarray:
    """The camera's view of the static scene: floor, table disc, wall ring and the arm's base.

    The base never moves, so every frame equals this one except where objects, the goal, the
    arm and the turntable's mark (which turns with the table) are: FrameDelta reads only those.
    """
    return render.background()


def _set_grad(param: torch.Tensor, grad: torch.Tensor) -> None:
    if param.grad is None:
        param.grad = grad.to(torch.float32).contiguous()
    else:
        param.grad.copy_(grad)


PORTABLE_ENV = "LADDER_PORTABLE"  # set to 1 to force the portable float32 path everywhere


def portable_forced() -> bool:
    """Whether the setting LADDER_PORTABLE=1 forces the portable path."""
    return os.environ.get(PORTABLE_ENV, "").strip().lower() in ("1", "true", "yes", "on")


@functools.cache
def _cpu_runs_bf16_kernels() -> bool:
    """Whether this CPU and torch build run the fast path's oneDNN bf16 kernels.

    oneDNN's bf16 convolution needs AVX-512 (BW/VL/DQ) or AVX-NE-CONVERT; on an AVX2-only CPU
    it raises at the first call. torch's own check is asked first, then one tiny call of the
    bf16 convolution proves it (a build may report support and still lack the kernel).
    """
    if not torch.backends.mkldnn.is_available():
        return False
    try:
        if not torch.ops.mkldnn._is_mkldnn_bf16_supported():
            return False
        x = torch.zeros((1, 4, 4, 4), dtype=COMPUTE_DTYPE).to(memory_format=torch.channels_last)
        w = torch.zeros((2, 4, 3, 3), dtype=COMPUTE_DTYPE).to(memory_format=torch.channels_last)
        torch.ops.mkldnn._convolution_pointwise(
            x, w, None, [0, 0], [1, 1], [1, 1], 1, "relu", [], ""
        )
    except (RuntimeError, AttributeError):
        return False
    return True


def available() -> bool:
    """Whether the fast path may be used here: a capable CPU and torch, and not forced off."""
    return not portable_forced() and _cpu_runs_bf16_kernels()


def unavailable_reason() -> str | None:
    """Why the fast path is not used here, in words (tests' skips, benchmarks); None if it is."""
    if portable_forced():
        return f"fast path forced off by {PORTABLE_ENV}=1"
    if _cpu_runs_bf16_kernels():
        return None
    return (
        "fast path unavailable on this CPU/torch: oneDNN's bf16 kernels need AVX-512 BW/VL/DQ "
        f"or AVX-NE-CONVERT (torch reports {torch.backends.cpu.get_cpu_capability()})"
    )


def supports(policy: torch.nn.Module) -> bool:
    """Whether the fast path runs this policy: the paper's stride-1 net, on a capable CPU."""
    return (
        isinstance(getattr(policy, "architecture", None), PaperArchitecture)
        and policy.device.type == "cpu"
        and SpaceToDepth.for_architecture(policy.architecture) is not None
        and available()
    )


_SAMPLE_RUNS, _SAMPLE_RUN = 64, 64  # 4096 values a tensor, in 64 runs of 64 consecutive


def _weights_key(policy: PaperNet) -> tuple:
    """Identifies the current weights: storage, version counter, and a sample of the values.

    The sample catches in-place updates that do not bump the version counter, such as torch's
    fused optimizers. It is taken in runs of consecutive values spread over the tensor: 256
    cache lines for fc1 rather than 4096 for a strided sample, which matters because a
    single-frame call evicts them (the strided sample cost ~0.3 ms of a 2 ms call).
    """
    key = []
    for t in policy.parameters():
        flat = t.detach().reshape(-1)
        n = flat.numel()
        if n > _SAMPLE_RUNS * _SAMPLE_RUN:
            step = n // _SAMPLE_RUNS
            flat = flat[: _SAMPLE_RUNS * step].view(_SAMPLE_RUNS, step)[:, :_SAMPLE_RUN]
        key.append((t.data_ptr(), t._version, float(flat.sum(dtype=torch.float64))))
    return tuple(key)


def _inference_net(policy: PaperNet) -> FastNet:
    """A FastNet cached on the policy, rebuilt when any parameter changed since."""
    key = _weights_key(policy)
    cached = policy.__dict__.get("_fast_inference")
    if cached is None or cached[0] != key:
        policy.__dict__.pop("_fast_inference", None)  # free the old copy before building
        cached = (key, FastNet(policy, own_fc1=False))
        policy.__dict__["_fast_inference"] = cached
    return cached[1]


@torch.no_grad()
def fast_forward(policy: PaperNet, x: torch.Tensor) -> torch.Tensor:
    """policy(x) for (N, 3, 250, 250) 0/1 input, by the fast path where it applies."""
    if not supports(policy):
        return policy(x)
    return _inference_net(policy).forward(x.permute(0, 2, 3, 1))


@torch.no_grad()
def fast_forward_packed(policy: PaperNet, packed: np.ndarray) -> torch.Tensor:
    """Outputs for (N, 23438) packed frames, unpacking straight to the layout the path uses."""
    if not supports(policy):
        return policy(preprocess.unpack_to_tensor(packed).to(policy.device))
    return _inference_net(policy).forward_packed(np.asarray(packed))


@torch.no_grad()
def fast_act(policy: PaperNet, frames: np.ndarray) -> torch.Tensor:
    """(N, 250, 250, 3) uint8 frames -> (N, 4) normalised controls, as policy(binarised frames).

    One frame goes by background subtraction (FastNet.forward_frame: reads a fifth of fc1),
    several by the dense batched product (reads all of fc1 once for the whole batch).
    """
    binary = preprocess.binarise(frames)
    if binary.ndim == 3:
        binary = binary[None]
    if not len(binary):
        return torch.empty((0, policy.fc2.out_features))
    if not supports(policy):
        x = torch.from_numpy(binary).to(torch.float32).permute(0, 3, 1, 2)
        return policy(x.to(policy.device)).cpu()
    net = _inference_net(policy)
    if len(binary) == 1:
        return net.forward_frame(binary[0])
    return net.forward_folded(net.layout.fold_binary(binary))
