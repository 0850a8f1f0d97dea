"""Training and acting speed of the policy networks, side by side from one run.

Prints (repetitions interleaved so every path sees the same machine load; medians):
  - training samples/s of the paper's network (conv 5x11x11 -> FC 128 -> FC 4, batch 200) on
    the portable float32 path, and on the fast path (backend.learning.fastpath, bf16 oneDNN
    kernels) where this CPU and torch run it, else why not; the projected time of the paper's
    architecture-search run, 400 iterations x batch 200 (about 10 minutes on an Nvidia K40 in
    the paper; target <= 3.3 minutes where the fast path exists);
  - training samples/s of the default network (build_policy(): keypoint, batch 64);
  - one DAgger round's retrain of the default network on 8,000 frames under the default
    TrainingConfig rule (iterations_for(8000) batches; target <= 60 s on 2 cores, portable
    path): projected from its first iterations, or measured with --full-retrain;
  - single-frame act latency (and per frame of a batch of 32) of both networks, 1 and 2 threads.
With --paper-full it also runs the paper's 400 x 200 run on the portable path and on the fast
path where available (`--paper-full fast`: that one only) and reports the minutes.

The 2 cores are shared with other work, so numbers are noisy: the load average is printed, and
CPU seconds per iteration (process time, less sensitive to other processes) are given too.

    .venv/bin/python benchmarks/train.py [--reps 3] [--full-retrain] [--paper-full [fast]]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable

import numpy as np
import torch

from backend.learning import fastpath, preprocess
from backend.learning.dataset import LabelledDataset
from backend.learning.policy import PaperPolicy, Policy, build_policy
from backend.learning.training import TrainingConfig, train
from backend.sim import render, scenes
from backend.sim.limits import JOINT_LIMITS, STEP_BOUNDS
from backend.sim.world import World

PAPER_ITERATIONS, PAPER_BATCH = 400, 200
TARGET_MINUTES, K40_MINUTES = 3.3, 10.0
RETRAIN_FRAMES, RETRAIN_TARGET_S = 8000, 60.0


def cpu_model() -> str:
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown CPU"


def capability() -> str:
    return f"{cpu_model()}, torch CPU capability {torch.backends.cpu.get_cpu_capability()}"


class portable_forced:
    """Within the block LADDER_PORTABLE=1: the paper's network acts by its float32 module."""

    def __enter__(self) -> None:
        self.before = os.environ.get(fastpath.PORTABLE_ENV)
        os.environ[fastpath.PORTABLE_ENV] = "1"

    def __exit__(self, *exc: object) -> None:
        if self.before is None:
            os.environ.pop(fastpath.PORTABLE_ENV, None)
        else:
            os.environ[fastpath.PORTABLE_ENV] = self.before


def random_states(rng: np.random.Generator, n: int) -> np.ndarray:
    lo, hi = JOINT_LIMITS[:3, 0], JOINT_LIMITS[:3, 1]
    return np.column_stack([rng.uniform(lo, hi, (n, 3)), rng.uniform(-np.pi, np.pi, n)])


def add_random_rows(ds: LabelledDataset, n: int, rng: np.random.Generator) -> None:
    """Random packed frames, labels and states: the networks' cost does not depend on them."""
    packed = rng.integers(0, 256, (n, preprocess.BYTES_PER_FRAME), dtype=np.uint8)
    labels = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    ds.add_packed(packed, labels, states=random_states(rng, n), tier="analytical")


def make_dataset(n: int, seed: int = 0) -> LabelledDataset:
    ds = LabelledDataset(capacity=n)
    add_random_rows(ds, n, np.random.default_rng(seed))
    return ds


def time_training(policy: Policy, ds: LabelledDataset, config: TrainingConfig) -> dict:
    """Per-iteration wall and CPU seconds (first iteration excluded: warm-up) and setup time."""
    stamps: list[tuple[float, float]] = []
    start = (time.perf_counter(), time.process_time())
    train(
        policy,
        ds,
        config,
        on_iteration=lambda i, loss: stamps.append((time.perf_counter(), time.process_time())),
    )
    wall = np.diff([s[0] for s in stamps])
    cpu = np.diff([s[1] for s in stamps])
    return {
        "wall": float(np.median(wall)),
        "cpu": float(np.median(cpu)),
        "first": stamps[0][0] - start[0],
    }


def paper_policy(init: dict) -> PaperPolicy:
    policy = PaperPolicy()
    policy.load_state_dict(init)
    return policy


def training_figures(args: argparse.Namespace) -> None:
    torch.manual_seed(0)
    paper_init = PaperPolicy().state_dict()
    keypoint_init = build_policy().state_dict()
    fast = fastpath.unavailable_reason() is None
    ds = make_dataset(2 * PAPER_BATCH)
    ds.pooled(build_policy().architecture.pool)  # the keypoint network's cached input

    def keypoint() -> Policy:
        policy = build_policy()
        policy.load_state_dict(keypoint_init)
        return policy

    paper_cfg = {"batch_size": PAPER_BATCH, "optimizer": "sgd", "progress": False}
    keypoint_batch = TrainingConfig().batch_size
    rows: list[tuple[str, Callable[[], Policy], TrainingConfig, int]] = [
        (
            "paper, portable fp32",
            lambda: paper_policy(paper_init),
            TrainingConfig(iterations=args.paper_iterations + 1, path="portable", **paper_cfg),
            PAPER_BATCH,
        )
    ]
    if fast:
        rows.append(
            (
                "paper, fast bf16",
                lambda: paper_policy(paper_init),
                TrainingConfig(iterations=args.fast_iterations + 1, path="fast", **paper_cfg),
                PAPER_BATCH,
            )
        )
    rows.append(
        (
            "keypoint (default)",
            keypoint,
            TrainingConfig(iterations=args.keypoint_iterations + 1, progress=False),
            keypoint_batch,
        )
    )
    rows.append(
        (
            "keypoint, no gripper goal",  # the default before 18 Dec: what the input costs
            lambda: build_policy(gripper_goal=False),
            TrainingConfig(iterations=args.keypoint_iterations + 1, progress=False),
            keypoint_batch,
        )
    )
    if args.threads != 1:
        # A small network on a shared machine is often faster on one thread than on two.
        rows.append(
            (
                "keypoint, 1 thread",
                keypoint,
                TrainingConfig(iterations=args.keypoint_iterations + 1, progress=False),
                keypoint_batch,
            )
        )
    runs: dict[str, list[dict]] = {name: [] for name, *_ in rows}
    for rep in range(args.reps):
        for name, make, cfg, batch in rows:
            torch.set_num_threads(1 if name.endswith("1 thread") else args.threads)
            r = time_training(make(), ds, cfg)
            runs[name].append(r)
            print(
                f"  rep {rep + 1} {name:25s}: {r['wall'] * 1000:7.0f} ms/iteration "
                f"({batch / r['wall']:6.0f} samples/s), {r['cpu']:.2f} CPU-s/iteration",
                file=sys.stderr,
            )

    torch.set_num_threads(args.threads)
    threads = args.threads
    print(
        f"\nTraining, medians of {args.reps} interleaved repetitions "
        f"(paper's network: conv 5x11x11 -> 240x240x5 -> FC 128 -> FC 4; "
        f"keypoint: build_policy() defaults):"
    )
    print(
        f"{'network, path':27s} {'batch':>5s} {'samples/s':>10s} {'ms/iter':>8s} "
        f"{'CPU-s/iter':>10s} {'400x200 projected':>18s} {'idle estimate':>14s}"
    )
    medians = {}
    for name, _, _, batch in rows:
        wall = statistics.median(r["wall"] for r in runs[name])
        cpu = statistics.median(r["cpu"] for r in runs[name])
        medians[name] = (wall, cpu)
        projected = idle = ""
        if name.startswith("paper"):
            setup = max(statistics.median(r["first"] - r["wall"] for r in runs[name]), 0.0)
            projected = f"{(setup + PAPER_ITERATIONS * wall) / 60:13.2f} min"
            # On an idle machine a step takes about its CPU time spread over the threads.
            idle = f"{PAPER_ITERATIONS * cpu / threads / 60:10.2f} min"
        print(
            f"{name:27s} {batch:5d} {batch / wall:10.1f} {wall * 1000:8.0f} {cpu:10.2f} "
            f"{projected:>18s} {idle:>14s}"
        )
    status = fastpath.unavailable_reason()
    if status:
        print(f"paper, fast bf16: {status}")
        print(
            f"target {PAPER_ITERATIONS}x{PAPER_BATCH} <= {TARGET_MINUTES} min applies where the "
            f"fast path exists (K40 in the paper: ~{K40_MINUTES:.0f} min)"
        )
    else:
        portable, fastest = medians["paper, portable fp32"], medians["paper, fast bf16"]
        minutes = PAPER_ITERATIONS * fastest[0] / 60
        print(
            f"fast / portable speed-up: {portable[0] / fastest[0]:.2f}x wall, "
            f"{portable[1] / fastest[1]:.2f}x CPU; target {PAPER_ITERATIONS}x{PAPER_BATCH} <= "
            f"{TARGET_MINUTES} min (K40: ~{K40_MINUTES:.0f} min): "
            f"{'met' if minutes <= TARGET_MINUTES else 'NOT met'} at this load"
        )


def retrain_figures(args: argparse.Namespace) -> None:
    """One DAgger round's retrain of the default network on RETRAIN_FRAMES frames."""
    rng = np.random.default_rng(1)
    pool = build_policy().architecture.pool
    ds = LabelledDataset(capacity=args.retrain_frames)
    # The dataset grows round by round and its pooled cache with it: pool in chunks as DAgger
    # does (which also bounds this benchmark's memory), and time the pooling separately.
    pooling = 0.0
    chunk = 1000
    while len(ds) < args.retrain_frames:
        add_random_rows(ds, min(chunk, args.retrain_frames - len(ds)), rng)
        t0 = time.perf_counter()
        ds.pooled(pool)
        pooling += time.perf_counter() - t0
    config = TrainingConfig(progress=False)
    iterations = config.iterations_for(len(ds))
    torch.manual_seed(0)
    policy = build_policy()
    print(
        f"\nOne DAgger round's retrain, default network, {len(ds)} frames, default rule "
        f"(epochs {config.epochs:g}, batch {config.batch_size}, iterations in "
        f"[{config.min_iterations}, {config.max_iterations}]): {iterations} iterations; "
        f"target <= {RETRAIN_TARGET_S:.0f} s on 2 cores"
    )
    print(f"pooling the {len(ds)} frames (cached, once per frame over the run): {pooling:.1f} s")
    if args.full_retrain:
        t0, c0 = time.perf_counter(), time.process_time()
        train(policy, ds, config)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        how = "measured"
    else:
        sample = TrainingConfig(iterations=args.retrain_sample + 1, progress=False)
        r = time_training(policy, ds, sample)
        wall = r["first"] - r["wall"] + iterations * r["wall"]
        cpu = iterations * r["cpu"]
        how = f"projected from {args.retrain_sample} iterations"
    verdict = "met" if wall <= RETRAIN_TARGET_S else "NOT met"
    print(
        f"retrain {how}: {wall:.0f} s wall ({iterations * config.batch_size / wall:.0f} "
        f"samples/s), {cpu:.0f} CPU-s (idle estimate {cpu / torch.get_num_threads():.0f} s): "
        f"target {verdict} at this load"
    )


def scene_frames(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n frames of simulator scenes with 8 clutter objects, and the robot's state at each."""
    rng = np.random.default_rng(seed)
    frames: list[np.ndarray] = []
    states: list[np.ndarray] = []
    while len(frames) < n:
        world = World(scenes.sample_scene(rng, clutter=(8, 8)))
        for _ in range(10):
            control = rng.uniform(-1, 1, 4) * STEP_BOUNDS
            control[1] = abs(control[1])  # reach into the table
            for _ in range(3):
                world.step(control)
            frames.append(render.render(world))
            states.append(np.array(world.state, dtype=np.float64))
    return np.stack(frames[:n]), np.stack(states[:n])


def _medians(fn: Callable, items: list) -> tuple[float, float]:
    """(median wall ms, median CPU ms) of fn(item) over items, after one warm-up call."""
    fn(items[0])
    wall, cpu = [], []
    for item in items:
        t0, c0 = time.perf_counter(), time.process_time()
        fn(item)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return 1000 * statistics.median(wall), 1000 * statistics.median(cpu)


def act_figures(args: argparse.Namespace) -> None:
    torch.manual_seed(0)
    paper, keypoint = PaperPolicy().eval(), build_policy().eval()
    frames, states = scene_frames(args.frames)
    singles = list(range(len(frames)))
    batches = [slice(i, i + 32) for i in range(0, len(frames) - 31, 32)]

    def rows() -> dict[str, tuple[float, float]]:
        out: dict[str, tuple[float, float]] = {}
        with portable_forced():
            out["paper act, portable"] = _medians(lambda i: paper.act(frames[i]), singles)
            out["paper act_batch(32), portable"] = _medians(
                lambda s: paper.act_batch(frames[s]), batches
            )
        if fastpath.unavailable_reason() is None:
            out["paper act, fast"] = _medians(lambda i: paper.act(frames[i]), singles)
            out["paper act_batch(32), fast"] = _medians(
                lambda s: paper.act_batch(frames[s]), batches
            )
        out["keypoint act"] = _medians(lambda i: keypoint.act(frames[i], states[i]), singles)
        out["keypoint act_batch(32)"] = _medians(
            lambda s: keypoint.act_batch(frames[s], states[s]), batches
        )
        for key in out:
            if "batch" in key:
                out[key] = tuple(v / 32 for v in out[key])
        return out

    print(
        f"\nActing on {len(frames)} simulator frames (8 clutter objects), ms per frame, "
        f"wall / CPU, medians (batches: per frame):"
    )
    before = torch.get_num_threads()
    results = {}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        results[threads] = rows()
    torch.set_num_threads(before)
    print(f"{'':30s} {'1 thread':>16s} {'2 threads':>16s}")
    for key in results[1]:
        cells = [f"{results[t][key][0]:7.2f} / {results[t][key][1]:6.2f}" for t in (1, 2)]
        print(f"{key:30s} {cells[0]:>16s} {cells[1]:>16s}")
    status = fastpath.unavailable_reason()
    if status:
        print(f"paper act, fast: {status}")


def paper_full(args: argparse.Namespace) -> None:
    """The paper's 400 x 200 run, once per path asked for, measured."""
    torch.manual_seed(0)
    init = PaperPolicy().state_dict()
    big = make_dataset(4 * PAPER_BATCH, seed=2)
    unavailable = fastpath.unavailable_reason()
    fast = unavailable is None
    paths = [p for p in args.paper_full if p == "portable" or (p == "fast" and fast)]
    if "fast" in args.paper_full and not fast:
        print(f"paper 400x200, fast path: {unavailable}")
    for path in paths:
        cfg = TrainingConfig(
            iterations=PAPER_ITERATIONS,
            batch_size=PAPER_BATCH,
            optimizer="sgd",
            path=path,
            progress=False,
        )
        t0 = time.perf_counter()
        train(paper_policy(init), big, cfg)
        full = time.perf_counter() - t0
        target = (
            f"target <= {TARGET_MINUTES} min: {'met' if full / 60 <= TARGET_MINUTES else 'NOT met'}"
            if fast
            else f"the <= {TARGET_MINUTES} min target applies where the fast path exists"
        )
        print(
            f"measured {PAPER_ITERATIONS}x{PAPER_BATCH} run, {path} path: {full / 60:.2f} min "
            f"({PAPER_ITERATIONS * PAPER_BATCH / full:.0f} samples/s); {target}; "
            f"load average {os.getloadavg()[0]:.1f}"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3, help="interleaved repetitions per row")
    ap.add_argument(
        "--paper-iterations", type=int, default=3, help="portable paper iterations a repetition"
    )
    ap.add_argument(
        "--fast-iterations", type=int, default=8, help="fast paper iterations a repetition"
    )
    ap.add_argument(
        "--keypoint-iterations", type=int, default=8, help="keypoint iterations a repetition"
    )
    ap.add_argument("--retrain-frames", type=int, default=RETRAIN_FRAMES)
    ap.add_argument(
        "--retrain-sample", type=int, default=20, help="iterations the retrain is projected from"
    )
    ap.add_argument(
        "--full-retrain", action="store_true", help="measure the whole retrain (minutes)"
    )
    ap.add_argument(
        "--paper-full",
        nargs="*",
        choices=("portable", "fast"),
        help="also run the paper's 400 x 200 training on these paths (none named: both, the "
        "fast one where available): the portable one takes 12-25 minutes on 2 cores",
    )
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=64, help="simulator frames for acting")
    args = ap.parse_args(argv)
    if (
        min(args.reps, args.retrain_frames) < 1
        or min(
            args.paper_iterations,
            args.fast_iterations,
            args.keypoint_iterations,
            args.retrain_sample,
        )
        < 2
    ):
        raise SystemExit("need --reps >= 1 and at least 2 iterations per repetition")
    if args.frames < 32:
        raise SystemExit("need --frames >= 32 (one batch of 32)")
    torch.set_num_threads(args.threads)

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU {capability()}")
    print(f"fast path: {fastpath.unavailable_reason() or 'available (bf16 oneDNN kernels)'}")
    print(f"load average at start: {os.getloadavg()[0]:.1f} (2 cores shared: expect noise)")
    training_figures(args)
    retrain_figures(args)
    act_figures(args)
    if args.paper_full is not None:
        args.paper_full = args.paper_full or ["portable", "fast"]
        paper_full(args)
    print(f"load average at end: {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
