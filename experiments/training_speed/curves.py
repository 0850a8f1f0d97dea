"""Does the fast training path learn as well as the reference? Loss curves side by side.

Data: roll-outs in the simulator of a noisy analytical supervisor (its controls plus Gaussian
noise, so the states spread), every frame labelled by the analytical supervisor itself: a
learnable target read from the pixels (where the yellow goal is relative to the grey arm).
Both paths start from the same initial weights and see the same batches (same seed), for the
paper's run: 400 iterations x batch 200, momentum SGD. Afterwards each policy's loss on
held-out roll-outs is measured with the reference (float32) forward.

    .venv/bin/python experiments/training_speed/curves.py [--iterations 400] [--rollouts 20]

Writes experiments/training_speed/curves.json and curves.png. The reference path takes about
15 minutes on the 2 shared cores; the fast one about 3.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from backend.learning import preprocess
from backend.learning.dataset import LabelledDataset
from backend.learning.policy import PaperPolicy
from backend.learning.rollouts import rollout
from backend.learning.training import TrainingConfig, surrogate_loss, train
from backend.sim import limits
from backend.sim.scenes import sample_scene
from backend.supervisors.analytical import AnalyticalSupervisor
from backend.supervisors.base import Observation

HERE = Path(__file__).resolve().parent


class NoisyAnalytical:
    """The analytical supervisor's control plus seeded Gaussian noise (a wandering driver)."""

    tier = "analytical"
    cost_per_demo = 0.0

    def __init__(self, noise: float = 0.5) -> None:
        self.inner = AnalyticalSupervisor()
        self.noise = noise
        self.rng = np.random.default_rng(0)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed + 10_000)

    def control(self, obs: Observation) -> np.ndarray:
        c = self.inner.control(obs) + self.rng.normal(0.0, self.noise, 4) * limits.STEP_BOUNDS
        return limits.clip_control(c)


def synthetic_dataset(n: int, seed: int) -> LabelledDataset:
    """Frames with a yellow 40-px square (the goal) and three red distractor rectangles on a
    grey table; the label is a known function of where the square is: rotation follows its
    column, extension its row, gripper open, turntable still."""
    rng = np.random.default_rng(seed)
    frames = np.full((n, 250, 250, 3), 90, np.uint8)
    pos = rng.integers(0, 211, (n, 2))
    for f, (y, x) in zip(frames, pos, strict=True):
        for _ in range(3):
            ry, rx = rng.integers(0, 220, 2)
            hh, ww = rng.integers(12, 45, 2)
            f[ry : ry + hh, rx : rx + ww] = (220, 30, 30)
        f[y : y + 40, x : x + 40] = (240, 220, 20)
    u = (pos - 105) / 105 * 0.9
    controls = np.stack([u[:, 1], u[:, 0], np.ones(n), np.zeros(n)], axis=1) * limits.STEP_BOUNDS
    ds = LabelledDataset(capacity=n)
    ds.add(frames, controls, states=np.zeros((n, 4)), tier="analytical")  # the net ignores them
    return ds


def build_dataset(n_rollouts: int, first_seed: int) -> LabelledDataset:
    ds = LabelledDataset(capacity=n_rollouts * limits.T)
    driver, labeller = NoisyAnalytical(), AnalyticalSupervisor()
    for i in range(n_rollouts):
        seed = first_seed + i
        config = sample_scene(np.random.default_rng(seed), clutter=(2, 6), shapes="train")
        r = rollout(driver, config, seed=seed, supervisor=labeller)
        ds.add(r.frames, r.supervisor_controls, states=r.states, tier="analytical", rollout_id=seed)
    return ds


@torch.no_grad()
def reference_loss(policy: PaperPolicy, ds: LabelledDataset) -> float:
    """Mean surrogate loss with the float32 nn.Module forward (the definition of the net)."""
    total = 0.0
    for s in range(0, len(ds), 100):
        x = preprocess.unpack_to_tensor(ds.packed[s : s + 100]).contiguous()
        y = torch.from_numpy(ds.controls[s : s + 100])
        total += float(surrogate_loss(policy(x), y)) * len(y)
    return total / len(ds)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=400)
    ap.add_argument("--batch", type=int, default=200)
    ap.add_argument("--rollouts", type=int, default=10, help="training roll-outs (x100 frames)")
    ap.add_argument("--held-out", type=int, default=2, help="held-out roll-outs (x100 frames)")
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument(
        "--data",
        choices=("synthetic", "sim"),
        default="synthetic",
        help="synthetic: a known function of a drawn square (learns in ~100 iterations); "
        "sim: analytical-supervisor labels on simulator roll-outs (learns far slower)",
    )
    ap.add_argument("--out", type=Path, default=HERE)
    ap.add_argument("--plot-only", action="store_true", help="redraw curves.png from curves.json")
    args = ap.parse_args(argv)
    if args.plot_only:
        plot(json.loads((args.out / "curves.json").read_text()), args.out / "curves.png")
        return 0
    torch.set_num_threads(2)

    t0 = time.perf_counter()
    if args.data == "sim":
        train_ds = build_dataset(args.rollouts, first_seed=1000)
        test_ds = build_dataset(args.held_out, first_seed=9000)
    else:
        train_ds = synthetic_dataset(args.rollouts * limits.T, seed=1000)
        test_ds = synthetic_dataset(args.held_out * limits.T, seed=9000)
    print(
        f"data: {len(train_ds)} train / {len(test_ds)} held-out frames "
        f"in {time.perf_counter() - t0:.0f} s",
        file=sys.stderr,
    )

    torch.manual_seed(0)
    init = PaperPolicy().state_dict()
    results: dict[str, dict] = {}
    for path in ("fast", "portable"):
        policy = PaperPolicy()
        policy.load_state_dict(init)
        config = TrainingConfig(
            iterations=args.iterations, batch_size=args.batch, lr=args.lr, path=path
        )
        start = time.perf_counter()
        losses = train(policy, train_ds, config)
        seconds = time.perf_counter() - start
        results[path] = {
            "train_losses": losses,
            "seconds": seconds,
            "held_out_loss": reference_loss(policy, test_ds),
            "train_loss_reference_forward": reference_loss(policy, train_ds),
        }
        print(
            f"{path}: {seconds:.0f} s, held-out loss {results[path]['held_out_loss']:.4f}",
            file=sys.stderr,
        )
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"curves_{path}.json").write_text(json.dumps(results[path]))
    init_policy = PaperPolicy()
    init_policy.load_state_dict(init)
    summary = {
        "what": "training loss per iteration, same init and batches; held-out loss by fp32 forward",
        "data": args.data,
        "iterations": args.iterations,
        "batch_size": args.batch,
        "optimizer": "sgd momentum 0.9",
        "lr": TrainingConfig(iterations=1, lr=args.lr).learning_rate,
        "train_frames": len(train_ds),
        "held_out_frames": len(test_ds),
        "held_out_loss_at_init": reference_loss(init_policy, test_ds),
        "label_variance_held_out": float(
            ((test_ds.controls - test_ds.controls.mean(0)) ** 2).sum(1).mean()
        ),
        "paths": results,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "curves.json").write_text(json.dumps(summary, indent=1))
    plot(summary, args.out / "curves.png")
    return 0


def plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(
        2, 1, figsize=(7, 6), sharex=True, gridspec_kw={"height_ratios": [3, 1]}
    )
    k = 10
    styles = {"portable": ("tab:blue", "-", 4.0), "fast": ("tab:orange", "--", 1.8)}
    for name, (colour, ls, lw) in styles.items():
        r = summary["paths"][name]
        losses = np.asarray(r["train_losses"])
        smooth = np.convolve(losses, np.ones(k) / k, mode="valid")
        ax.plot(losses, color=colour, alpha=0.25, lw=0.8)
        ax.plot(
            np.arange(k - 1, len(losses)),
            smooth,
            color=colour,
            ls=ls,
            lw=lw,
            label=f"{name}: held-out loss {r['held_out_loss']:.4f}",
        )
    ax.axhline(
        summary["label_variance_held_out"],
        color="grey",
        ls=":",
        lw=1,
        label="held-out label variance (predicting the mean)",
    )
    ax.set_ylabel("training loss (batch mean of\nsummed squared error)")
    ax.set_yscale("log")
    ax.set_title(
        f"Fast vs reference path: same init, same batches, {summary['train_frames']} frames\n"
        f"(SGD momentum 0.9, lr {summary['lr']}; {k}-iteration moving average)"
    )
    ax.legend(fontsize=8)
    fast = np.asarray(summary["paths"]["fast"]["train_losses"])
    ref = np.asarray(summary["paths"]["portable"]["train_losses"])
    ax2.plot(100 * (fast - ref) / ref, color="tab:purple", lw=1)
    ax2.axhline(0, color="grey", lw=0.8)
    ax2.set_ylabel("fast - reference\n(% of reference)")
    ax2.set_xlabel(f"iteration (batch {summary['batch_size']})")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    sys.exit(main())
