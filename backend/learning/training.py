"""Training the policy on a LabelledDataset: weighted squared-L2 surrogate loss, Adam or SGD.

Loss (the paper's surrogate): for a batch of frames with normalised labels y (limits.
normalise_control) and policy outputs p, the squared L2 distance per frame summed over the 4
controls, averaged over frames. Two settings weight it, both measured in experiments/architecture:
`rotation_weight` scales the rotation component (rotation is a few per cent of the analytical
tier's loss, though turning the wrong way is what fails a grasp), and `hold_weight` scales frames
whose label is "hold still" in rotation, extension and turntable (most of the simulated expert's
frames once it holds the goal). The frame-weighted mean is normalised by the weights' sum, so
with both at 1 this is the paper's loss. DAgger's ε test (mean_loss) is always the unweighted one.
`loss` "l1" puts the absolute error in place of the square (measured worse; l2 is the default).
`shift` moves each of the keypoint network's training frames by a random offset of up to that
many pixels (augmentation; seeded by `seed` like the batches).

How long: a round trains for `epochs` passes over its dataset, at least `min_iterations` and at
most `max_iterations` batches (an explicit `iterations` overrides the rule), so a round's training
grows with the data instead of a fixed count whatever its size.

Batches of `batch_size` are drawn without replacement, epoch by epoch, from a numpy Generator
seeded with `config.seed`: the same policy, data and config give the same result (on CPU).

Paths: the paper's network has a fast path (backend.learning.fastpath: folded convolution in
bfloat16 on the CPU's bf16 matrix kernels) where the CPU and torch support it; every network has
the portable float32 path (nn.Module autograd, channels-last). path "fast" uses the fast one where
it applies and the portable one elsewhere; "portable" (or LADDER_PORTABLE=1) forces the portable.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from backend.learning import fastpath, preprocess
from backend.learning.dataset import LabelledDataset
from backend.learning.policy import (
    TURN_CANDIDATES,
    KeypointPolicy,
    Policy,
    candidate_lanes,
    goal_in_gripper,
)
from backend.learning.training_config import (  # noqa: F401 - importable from here too
    DEFAULT_LR,
    LOSSES,
    OPTIMIZERS,
    PATHS,
    TrainingConfig,
)
from backend.sim import limits
from backend.sim.limits import normalise_control

EVAL_BATCH = 200
HOLD_TOLERANCE = 1e-3  # |normalised label| below this in rotation, extension, turntable: "hold"


def _optimizer(params: list[torch.Tensor], config: TrainingConfig) -> torch.optim.Optimizer:
    lr, wd = config.learning_rate, config.weight_decay
    cpu = all(p.device.type == "cpu" for p in params)
    if config.optimizer == "sgd":
        return torch.optim.SGD(
            params, lr=lr, momentum=config.momentum, weight_decay=wd, fused=cpu or None
        )
    return torch.optim.Adam(params, lr=lr, weight_decay=wd, fused=cpu or None)


class BatchSampler:
    """Seeded minibatch indices: a fresh permutation every epoch, batches of min(size, N)."""

    def __init__(self, n: int, batch_size: int, seed: int) -> None:
        self.n, self.batch = n, min(batch_size, n)
        self.rng = np.random.default_rng(seed)
        self.order = self.rng.permutation(n)
        self.pos = 0

    def next(self) -> np.ndarray:
        if self.pos + self.batch > self.n:
            self.order, self.pos = self.rng.permutation(self.n), 0
        idx = self.order[self.pos : self.pos + self.batch]
        self.pos += self.batch
        return np.sort(idx)  # sorted rows gather faster from the packed array


def random_shift(x: torch.Tensor, pixels: int, generator: torch.Generator) -> torch.Tensor:
    """Each image of (N, C, H, W) moved by its own random offset of up to `pixels` each way,
    the edge pixels repeated into the gap; channels-last, the layout the keypoint trunk reads.

    Training shifts the uint8 counts before they become floats, in a channels-last buffer:
    a quarter of the bytes, and no separate layout change (benchmarks/train.py).
    """
    if pixels == 0:
        return x.contiguous(memory_format=torch.channels_last)
    n, c, h, w = x.shape
    p = pixels
    image = x.permute(0, 2, 3, 1)  # (N, H, W, C)
    padded = x.new_empty(n, h + 2 * p, w + 2 * p, c)
    padded[:, p : p + h, p : p + w] = image
    padded[:, :p, p : p + w] = image[:, :1]  # edges repeated: rows, then columns
    padded[:, p + h :, p : p + w] = image[:, -1:]
    padded[:, :, :p] = padded[:, :, p : p + 1]
    padded[:, :, p + w :] = padded[:, :, p + w - 1 : p + w]
    offsets = torch.randint(0, 2 * p + 1, (n, 2), generator=generator).tolist()
    moved = x.new_empty(n, h, w, c)
    for k, (i, j) in enumerate(offsets):
        moved[k] = padded[k, i : i + h, j : j + w]
    return moved.permute(0, 3, 1, 2)


def surrogate_loss(outputs: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Mean over the batch of the summed squared error over the 4 normalised controls."""
    return ((outputs - labels) ** 2).sum(dim=1).mean()


class LossWeights:
    """The weighted surrogate's per-component and per-frame weights for a dataset's labels."""

    def __init__(self, labels: torch.Tensor, config: TrainingConfig) -> None:
        self.component = torch.ones(4)
        self.component[0] = float(config.rotation_weight)
        moving = labels[:, (0, 1, 3)].abs().amax(dim=1) >= HOLD_TOLERANCE
        self.frame = torch.where(moving, 1.0, float(config.hold_weight))
        self.absolute = config.loss == "l1"

    def loss(self, outputs: torch.Tensor, labels: torch.Tensor, idx: np.ndarray) -> torch.Tensor:
        """The batch's weighted loss (differentiable: the portable path backpropagates it).

        outputs (N, 4), or (N, M, 4) for an ensemble's members: then the mean of the members'
        losses, so each member learns from its own error alone.
        """
        w = self.frame[idx].to(outputs.device)
        diff = outputs - (labels[:, None] if outputs.ndim == 3 else labels)
        error = diff.abs() if self.absolute else diff * diff
        per_frame = (error * self.component.to(outputs.device)).sum(-1)
        if per_frame.ndim == 2:
            per_frame = per_frame.mean(1)
        return (per_frame * w).sum() / w.sum().clamp_min(1e-12)

    def grad(self, outputs: torch.Tensor, labels: torch.Tensor, idx: np.ndarray) -> torch.Tensor:
        """d loss / d outputs, for the fast path, which has no autograd."""
        w = self.frame[idx]
        diff = outputs - labels
        d_error = diff.sign() if self.absolute else 2.0 * diff
        return d_error * self.component * (w / w.sum().clamp_min(1e-12))[:, None]


def train(
    policy: Policy,
    dataset: LabelledDataset,
    config: TrainingConfig,
    *,
    on_iteration: Callable[[int, float], None] | None = None,
) -> list[float]:
    """Train `policy` in place; the loss of each step (config.iterations_for(len(dataset)) steps).

    on_iteration(i, loss) is called after step i (0-based). With the fast path the policy's
    fc1 weight is written back when training ends (also on an exception), not every step.
    """
    if not isinstance(dataset, LabelledDataset):
        raise ValueError(f"dataset must be a LabelledDataset, got {type(dataset).__name__}")
    if len(dataset) == 0:
        raise ValueError("cannot train on an empty dataset")
    iterations = config.iterations_for(len(dataset))
    sampler = BatchSampler(len(dataset), config.batch_size, config.seed)
    labels = torch.from_numpy(dataset.controls)
    weights = LossWeights(labels, config)
    fast = config.path == "fast" and fastpath.supports(policy)
    policy.train()
    losses: list[float] = []
    bar = tqdm(
        total=iterations, desc="train", unit="it", file=sys.stderr, disable=not config.progress
    )

    def step_done(i: int, loss: float) -> None:
        _record(losses, loss, i, bar, on_iteration)

    try:
        if fast:
            _train_fast(policy, dataset, labels, weights, sampler, config, iterations, step_done)
        else:
            _train_portable(
                policy, dataset, labels, weights, sampler, config, iterations, step_done
            )
    finally:
        bar.close()
        policy.eval()
        policy.__dict__.pop("_fast_inference", None)  # its bf16 weights are stale now
        policy.__dict__.pop("turn_log_weights", None)  # the last batch's, with its graph
    return losses


def _record(
    losses: list[float],
    loss: float,
    i: int,
    bar: tqdm,
    on_iteration: Callable[[int, float], None] | None,
) -> None:
    if not math.isfinite(loss):
        raise ValueError(
            f"training diverged at iteration {i} (loss {loss}); lower the learning rate"
        )
    losses.append(loss)
    bar.update(1)
    if i % 10 == 0:
        bar.set_postfix(loss=f"{loss:.4f}")
    if on_iteration is not None:
        on_iteration(i, loss)


def hindsight_turns(dataset: LabelledDataset) -> np.ndarray:
    """(N,) for each frame, the index of TURN_CANDIDATES nearest the turn its roll-out's labels
    ask for from that frame on (the sum of their turntable components from its time step on),
    among the turns within the table's limits. In a demonstration that is the turn the supervisor
    went on to make: the choice its first label only points toward. A frame of no roll-out (id
    -1) counts its own label alone."""
    step = float(limits.STEP_BOUNDS[3])
    remaining = dataset.controls[:, 3].astype(np.float64) * step
    for rollout in np.unique(dataset.rollout_ids[dataset.rollout_ids >= 0]):
        rows = np.flatnonzero(dataset.rollout_ids == rollout)
        rows = rows[np.argsort(dataset.ts[rows], kind="stable")]
        remaining[rows] = np.cumsum(remaining[rows][::-1])[::-1]
    candidates = TURN_CANDIDATES.double().numpy()
    table = dataset.states[:, 3]
    distance = np.abs(candidates[None, :] - remaining[:, None])
    distance[np.abs(table[:, None] + candidates[None, :]) > math.pi + 1e-6] = np.inf
    return distance.argmin(axis=1)


@torch.no_grad()
def frame_measures(
    policy: KeypointPolicy, pooled: np.ndarray, states: torch.Tensor | None
) -> dict[str, Any]:
    """What the keypoint network measures from each frame without parameters, once per frame
    for a whole training run (forward_members' keywords): goal_in_gripper's offsets (the
    frame's random shifts leave them as they are: both centroids move alike) and
    candidate_lanes' clutter (measured on the frame as acting sees it, unshifted). They took
    most of a training step's time where they were measured batch by batch."""
    a = policy.architecture
    goals: list[torch.Tensor] = []
    lanes: list[tuple[torch.Tensor, torch.Tensor]] = []
    for s in range(0, len(pooled), EVAL_BATCH):
        x, state = policy.pooled_input(pooled[s : s + EVAL_BATCH]), states[s : s + EVAL_BATCH]
        if a.gripper_goal:
            goals.append(goal_in_gripper(x, state))
        if a.turn_candidates:
            lanes.append(candidate_lanes(x, state))
    measures: dict[str, Any] = {}
    if goals:
        measures["gripper_goal"] = torch.cat(goals)
    if lanes:
        measures["lanes"] = tuple(torch.cat(part) for part in zip(*lanes, strict=True))
    return measures


def _rows(measure: Any, idx: np.ndarray, dev: torch.device) -> Any:
    if isinstance(measure, tuple):
        return tuple(m[idx].to(dev) for m in measure)
    return measure[idx].to(dev)


def _train_portable(
    policy, dataset, labels, weights, sampler, config, iterations, step_done
) -> None:
    dev = policy.device
    opt = _optimizer(list(policy.parameters()), config)
    states = preprocess.state_features(dataset.states) if policy.uses_state else None
    pooled = isinstance(policy, KeypointPolicy)
    frames = dataset.pooled(policy.architecture.pool) if pooled else dataset.packed
    shifts = torch.Generator().manual_seed(config.seed)
    turns = None
    if pooled and policy.architecture.turn_candidates and config.turn_choice_weight > 0:
        turns = torch.from_numpy(hindsight_turns(dataset))
    measures = frame_measures(policy, frames, states) if pooled else {}
    for i in range(iterations):
        idx = sampler.next()
        s = states[idx].to(dev) if states is not None else None
        if pooled:
            counts = random_shift(torch.from_numpy(frames[idx]), config.shift, shifts)
            batch = {k: _rows(v, idx, dev) for k, v in measures.items()}
            out = policy.forward_members(policy.pooled_input(counts), s, **batch)
        else:
            out = policy(preprocess.unpack_to_tensor(frames[idx]).to(dev), s)
        loss = weights.loss(out, labels[idx].to(dev), idx)
        if turns is not None:
            choice = F.nll_loss(policy.turn_log_weights, turns[idx].to(dev))
            loss = loss + config.turn_choice_weight * choice
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step_done(i, loss.item())


def _train_fast(policy, dataset, labels, weights, sampler, config, iterations, step_done) -> None:
    net = fastpath.FastNet(policy, own_fc1=True)
    p = policy
    params = [p.conv.weight, p.conv.bias, net.fc1_weight, p.fc1.bias, p.fc2.weight, p.fc2.bias]
    opt = _optimizer(params, config)
    try:
        for i in range(iterations):
            idx = sampler.next()
            with torch.no_grad():
                out = net.forward_packed(dataset.packed[idx], keep=True)
                y = labels[idx]
                loss = weights.loss(out, y, idx)
                net.backward(weights.grad(out, y, idx))
            opt.step()
            net.refresh()
            step_done(i, float(loss))
    finally:
        net.write_back()
        policy.__dict__.pop("_fast_inference", None)


@torch.no_grad()
def predict(
    policy: Policy,
    data: LabelledDataset | np.ndarray,
    states: np.ndarray | None = None,
    *,
    batch_size: int = EVAL_BATCH,
) -> np.ndarray:
    """Normalised outputs (N, 4) float32 for a dataset's frames (and states) or for
    (N, 250, 250, 3) uint8 frames with their (N, 4) robot states."""
    policy.eval()
    fast = fastpath.supports(policy)
    outs: list[torch.Tensor] = []
    if isinstance(data, LabelledDataset):
        packed = data.packed
        feats = preprocess.state_features(data.states) if policy.uses_state else None
        pooled = (
            data.pooled(policy.architecture.pool) if isinstance(policy, KeypointPolicy) else None
        )
        for s in range(0, len(packed), batch_size):
            chunk = slice(s, s + batch_size)
            f = feats[chunk].to(policy.device) if feats is not None else None
            if fast:
                outs.append(fastpath.fast_forward_packed(policy, packed[chunk]))
            elif pooled is not None:
                outs.append(policy.forward_pooled(policy.pooled_input(pooled[chunk]), f))
            else:
                outs.append(policy(preprocess.unpack_to_tensor(packed[chunk]).to(policy.device), f))
    else:
        frames = np.asarray(data)
        if frames.ndim != 4:
            raise ValueError(f"frames must be (N, 250, 250, 3) uint8, got shape {frames.shape}")
        for s in range(0, len(frames), batch_size):
            chunk = frames[s : s + batch_size]
            chunk_states = None if states is None else np.asarray(states)[s : s + batch_size]
            if fast:
                x = preprocess.frames_to_tensor(chunk)
                outs.append(fastpath.fast_forward(policy, x))
            else:
                outs.append(policy.act_normalised(chunk, chunk_states))
    if not outs:
        return np.empty((0, 4), np.float32)
    return torch.cat([o.float().cpu() for o in outs]).numpy()


def mean_loss(
    policy: Policy,
    data: LabelledDataset | np.ndarray,
    controls_physical: np.ndarray | None = None,
    states: np.ndarray | None = None,
    *,
    batch_size: int = EVAL_BATCH,
) -> float:
    """The policy's mean surrogate loss against labels (DAgger's ε test; unweighted).

    data: a LabelledDataset (its own labels are used unless controls_physical is given) or
    (N, 250, 250, 3) uint8 frames with controls_physical (N, 4) labels and their (N, 4) states.
    """
    if isinstance(data, LabelledDataset):
        n = len(data)
        labels = data.controls if controls_physical is None else None
    else:
        if controls_physical is None:
            raise ValueError("mean_loss on raw frames needs controls_physical labels")
        n = len(np.asarray(data))
        labels = None
    if n == 0:
        raise ValueError("mean_loss needs at least one frame")
    if labels is None:
        controls = np.asarray(controls_physical, dtype=np.float64)
        if controls.shape != (n, 4):
            raise ValueError(
                f"controls must have shape ({n}, 4) for {n} frames, got {controls.shape}"
            )
        labels = normalise_control(controls).astype(np.float32)
    outputs = predict(policy, data, states, batch_size=batch_size)
    return float(((outputs.astype(np.float64) - labels) ** 2).sum(1).mean())
