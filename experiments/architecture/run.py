"""The architecture search (like the paper's grid search), ranked on validation configurations.

SIMULATION results: the demonstrations come from the simulated expert (sim_expert), and every
candidate is scored on the 20 validation configurations (backend.sim.scenes.VALIDATION_SET, built
from training shapes by the test set's recipe), never on the test set.

    run.py data   [--demos 40] [--jobs 2]     # the fixed dataset: sim_expert demonstrations
    run.py search [--seeds 2] [--only NAME] [--part I/N]   # train + score each candidate (resumes)
    run.py report                             # results.md, scores.png / scores.svg

The search trains on the first SEARCH_DEMOS demonstrations (the size of the behaviour-cloning
target). Every (candidate, seed) is saved to results-IofN.json as it finishes, and a rerun
skips those (whichever file holds them), so the study can be stopped and resumed; `--part I/N`
runs every N-th candidate from the I-th, so N processes share the search. Data are regenerated,
not committed (data/ is ignored).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from backend.learning.dataset import LabelledDataset  # noqa: E402
from backend.learning.demos import collect_demos, demo_configs  # noqa: E402
from backend.learning.evaluation import evaluate, score_confidence_interval  # noqa: E402
from backend.learning.policy import PolicyController, build_policy  # noqa: E402
from backend.learning.training import TrainingConfig, train  # noqa: E402
from backend.sim.scenes import VALIDATION_SET  # noqa: E402

DATA = HERE / "data"
SEARCH_DEMOS = 20
DATA_SEED = 1000  # the demonstrations' scenes: training shapes, seed 1000, 1001, ...
TIER = "sim_expert"

# One change from the base at a time (the paper's grid search varied one axis at a time too).
BASE_NET: dict[str, Any] = {  # the first base; settings added since off, as they were run
    "network": "keypoint",
    "channels": 32,
    "members": 1,
    "gripper_goal": False,
}
BASE_TRAIN: dict[str, Any] = {"hold_weight": 1.0}
CANDIDATES: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "keypoint": ({}, {}),
    "keypoint, image only": ({"use_state": False, "gripper_goal": False}, {}),
    "keypoint, pool 2": ({"pool": 2}, {}),
    "keypoint, 16 channels": ({"channels": 16}, {}),
    "keypoint, lr 3e-4": ({}, {"lr": 3e-4}),
    "keypoint, momentum SGD 0.01": ({}, {"optimizer": "sgd", "lr": 0.01}),
    "keypoint, rotation weight 4": ({}, {"rotation_weight": 4.0}),
    "keypoint, hold weight 0.3": ({}, {"hold_weight": 0.3}),
    "keypoint, 10 epochs": ({}, {"epochs": 10.0}),
    "keypoint, default init": ({"small_head": False}, {}),
    # The best single changes of the first pass (seed 0), together.
    "keypoint, 16 channels, hold weight 0.3": ({"channels": 16}, {"hold_weight": 0.3}),
    "keypoint, image only, 16 channels, hold weight 0.3": (
        {"use_state": False, "channels": 16, "gripper_goal": False},
        {"hold_weight": 0.3},
    ),
    # Third pass, from the winner of the first two: the loss (the simulated expert's moving
    # labels are mostly saturated at a step bound; the squared error averages disagreeing ones).
    "keypoint, 16 channels, hold weight 0.3, l1 loss": (
        {"channels": 16},
        {"hold_weight": 0.3, "loss": "l1"},
    ),
    "keypoint, 16 channels, l1 loss": ({"channels": 16}, {"loss": "l1"}),
    "keypoint, 16 channels, hold weight 0.3, pool 4": (
        {"channels": 16, "pool": 4},
        {"hold_weight": 0.3},
    ),
    # Fourth pass: the winner's seed-to-seed spread is wide (0.75-1.60 on validation), so the
    # median of 3 independently initialised copies, and full resolution.
    "keypoint, 16 channels, hold weight 0.3, median of 3": (
        {"channels": 16, "members": 3},
        {"hold_weight": 0.3},
    ),
    "keypoint, 16 channels, hold weight 0.3, pool 1": (
        {"channels": 16, "pool": 1},
        {"hold_weight": 0.3},
    ),
    # The paper's net on the portable path: fixed 300 batches (its 37M parameters make epochs
    # unaffordable on 2 AVX2 cores); its fan-in-scaled Adam rate (experiments/learning).
    "paper": ({"network": "paper"}, {"iterations": 300, "lr": 6.25e-5}),
    # Fifth pass: the winner on demonstrations with perturbed execution (DART; `run.py data
    # --noise S`): the same 20 scenes and labels' count, the expert recovering from small errors.
    "keypoint, 16 channels, hold weight 0.3, DART noise 0.2": (
        {"channels": 16},
        {"hold_weight": 0.3},
    ),
    "keypoint, 16 channels, hold weight 0.3, DART noise 0.4": (
        {"channels": 16},
        {"hold_weight": 0.3},
    ),
    # Sixth pass: each control classified into 5 or 11 levels (two-hot cross-entropy, acted on
    # by the likeliest level): measured worse, and its code (commit 914f662) not kept.
    # Seventh pass: random shifts of the training frames (DrQ), for scenes of other shapes.
    "keypoint, 16 channels, hold weight 0.3, shift 2": (
        {"channels": 16},
        {"hold_weight": 0.3, "shift": 2},
    ),
    "keypoint, 16 channels, hold weight 0.3, shift 4": (
        {"channels": 16},
        {"hold_weight": 0.3, "shift": 4},
    ),
    "keypoint, 16 channels, hold weight 0.3, shift 8": (
        {"channels": 16},
        {"hold_weight": 0.3, "shift": 8},
    ),
    # Eighth pass: the frame also turned back by the table's angle (`table_frame`), so the
    # scene stands still in it while the table turns: the angle to turn to is one function of
    # the scene (the default's failures stop turning short or turn the wrong way).
    "keypoint, 16 channels, hold weight 0.3, shift 4, table frame": (
        {"channels": 16, "table_frame": True},
        {"hold_weight": 0.3, "shift": 4},
    ),
    # Ninth pass: a polar glimpse around the goal, angle 0 toward the arm's base, read by
    # circular convolutions over the angle (`lane_glimpse`): "which way round is the nearest
    # clear lane" becomes one pattern in every scene instead of a new layout of keypoints.
    # Its first version ("..., lane glimpse" in the results: clutter, goal, arm and wall masks;
    # not committed) fitted the demonstrations 3x closer (loss 0.015 against 0.05) and scored
    # less. Today's reads the clutter only, with and without the trunk's keypoints.
    "lane glimpse of clutter, no keypoints, hold weight 0.3, shift 4": (
        {"channels": 16, "lane_glimpse": True, "image_keypoints": False},
        {"hold_weight": 0.3, "shift": 4},
    ),
    "keypoint, 16 channels, hold weight 0.3, shift 4, lane glimpse of clutter": (
        {"channels": 16, "lane_glimpse": True},
        {"hold_weight": 0.3, "shift": 4},
    ),
    # Tenth pass: the table's turn chosen among 36 candidate turns by one scorer shared by all
    # of them, reading the clutter along each turn's lane (architecture turn_candidates).
    "keypoint, 16 channels, hold weight 0.3, shift 4, turn candidates": (
        {"channels": 16, "turn_candidates": True},
        {"hold_weight": 0.3, "shift": 4, "turn_choice_weight": 0.0},
    ),
    # ... and the choice also taught by the turn each demonstration went on to make from each
    # frame (training.hindsight_turns), not only by the turntable label's direction.
    "keypoint, 16 channels, hold weight 0.3, shift 4, turn candidates, hindsight choice": (
        {"channels": 16, "turn_candidates": True},
        {"hold_weight": 0.3, "shift": 4, "turn_choice_weight": 1.0},
    ),
    # The winner's seed-to-seed spread (0.95-1.65) is the widest thing in the table: a median of
    # three independently initialised copies, with today's shifts.
    "keypoint, 16 channels, hold weight 0.3, shift 4, median of 3": (
        {"channels": 16, "members": 3},
        {"hold_weight": 0.3, "shift": 4},
    ),
    # Weight decay (never searched before), on the default and on the glimpse that overfitted.
    "keypoint, 16 channels, hold weight 0.3, shift 4, weight decay 1e-3": (
        {"channels": 16},
        {"hold_weight": 0.3, "shift": 4, "weight_decay": 1e-3},
    ),
    "keypoint, 16 channels, hold weight 0.3, shift 4, lane glimpse of clutter, weight decay 1e-3": (
        {"channels": 16, "lane_glimpse": True},
        {"hold_weight": 0.3, "shift": 4, "weight_decay": 1e-3},
    ),
    # Does the default learn more from more demonstrations (twice the labels: not the BC target's
    # budget, a measure of where the limit is)? Needs `run.py data --demos 40`.
    "keypoint, 16 channels, hold weight 0.3, shift 4, 40 demos": (
        {"channels": 16},
        {"hold_weight": 0.3, "shift": 4},
    ),
    # The default's failures also stall (near-zero controls where the expert would turn):
    # "hold" frames weigh less still.
    "keypoint, 16 channels, hold weight 0.1, shift 4": (
        {"channels": 16},
        {"hold_weight": 0.1, "shift": 4},
    ),
    # Eleventh pass (batch 18dec-amd: the base run again beside them, same machine and data): 9
    # of the turn candidates' 14 failures (seed 0) had turned the table right and failed in the
    # reach: the goal's offset from the gripper as two numbers (architecture gripper_goal), so
    # "reach on or hold" need not be read off keypoints. Its first version measured the goal's
    # pixels from the gripper's place by the arm's joints ("gripper goal from the arm's joints"
    # in the results; not in the code): the training shifts of the frame, up to 2.4 cm, then
    # move the goal against the gripper by more than the reach's margin. Today's measures from
    # the gripper's pixels, which shift with it.
    "keypoint, 16 channels, hold weight 0.3, shift 4, gripper goal": (
        {"channels": 16, "gripper_goal": True},
        {"hold_weight": 0.3, "shift": 4},
    ),
    # ... and with the turn chosen among candidates, whose failures were mostly in the reach.
    "keypoint, 16 channels, hold weight 0.3, shift 4, turn candidates, gripper goal": (
        {"channels": 16, "turn_candidates": True, "gripper_goal": True},
        {"hold_weight": 0.3, "shift": 4, "turn_choice_weight": 0.0},
    ),
    "keypoint, 16 channels, hold weight 0.3, shift 4, turn candidates, hindsight choice, "
    "gripper goal": (
        {"channels": 16, "turn_candidates": True, "gripper_goal": True},
        {"hold_weight": 0.3, "shift": 4, "turn_choice_weight": 1.0},
    ),
}
# The demonstrations a candidate trains on, where not the first SEARCH_DEMOS unperturbed ones:
# (the perturbation of `run.py data --noise`, how many demonstrations).
CANDIDATE_DATA: dict[str, tuple[float, int]] = {
    "keypoint, 16 channels, hold weight 0.3, DART noise 0.2": (0.2, SEARCH_DEMOS),
    "keypoint, 16 channels, hold weight 0.3, DART noise 0.4": (0.4, SEARCH_DEMOS),
    "keypoint, 16 channels, hold weight 0.3, shift 4, 40 demos": (0.0, 40),
}


def _data_name(noise: float) -> str:
    return TIER if not noise else f"{TIER}-noise{noise:g}"


def _results_path(part: int, parts: int, batch: str | None) -> Path:
    return HERE / (
        f"results-{part}of{parts}.json" if not batch else f"results-{batch}-{part}of{parts}.json"
    )


def _load_results(path: Path) -> dict[str, Any]:
    if path.is_file():
        return json.loads(path.read_text())
    return {"tier": TIER, "validation_set": "VALIDATION_SET", "runs": []}


def _all_runs() -> tuple[list[dict[str, Any]], str]:
    """Every run of every results file, and the machines they ran on (a run's own, else its
    file's last)."""
    runs, machines = [], set()
    for path in sorted(HERE.glob("results-*.json")):
        data = json.loads(path.read_text())
        runs += data["runs"]
        machines |= {r.get("machine", data.get("machine", "?")) for r in data["runs"]}
    return runs, "; ".join(sorted(machines))


def _save_results(results: dict[str, Any], path: Path) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(results, indent=1) + "\n")
    tmp.replace(path)


def cmd_data(args: argparse.Namespace) -> None:
    DATA.mkdir(exist_ok=True)
    configs = demo_configs(args.demos, DATA_SEED)
    t0 = time.perf_counter()
    dataset, outcomes = collect_demos(
        TIER, configs, seed=DATA_SEED, processes=args.jobs, noise=args.noise
    )
    name = _data_name(args.noise)
    dataset.save(DATA / f"{name}.npz")
    meta = {
        "demos": args.demos,
        "noise": args.noise,
        "outcomes": outcomes,
        "seconds": time.perf_counter() - t0,
    }
    (DATA / f"{name}.json").write_text(json.dumps(meta) + "\n")
    print(f"{args.demos} demos, mean outcome {np.mean(outcomes):.2f}, {meta['seconds']:.0f} s")


def cmd_search(args: argparse.Namespace) -> None:
    datasets: dict[tuple[float, int], LabelledDataset] = {}

    def dataset_of(name: str) -> LabelledDataset:
        noise, demos = key = CANDIDATE_DATA.get(name, (0.0, SEARCH_DEMOS))
        if key not in datasets:
            full = LabelledDataset.load(DATA / f"{_data_name(noise)}.npz")
            if int(full.rollout_ids.max()) + 1 < demos:
                raise SystemExit(
                    f"{name} needs {demos} demonstrations: run.py data --demos {demos}"
                )
            datasets[key] = full.subset(full.rollout_ids < demos)
        return datasets[key]

    part, parts = (int(x) for x in args.part.split("/"))
    path = _results_path(part, parts, args.batch)
    results = _load_results(path)
    # by any part, in any file, of the same batch
    done = {(r["name"], r["seed"]) for r in _all_runs()[0] if r.get("batch") == args.batch}
    names = (args.only or list(CANDIDATES))[part::parts]
    torch.set_num_threads(args.threads)
    for seed in range(args.first_seed, args.seeds):
        for name in names:
            if (name, seed) in done:
                continue
            net, training = CANDIDATES[name]
            net = net if net.get("network") == "paper" else {**BASE_NET, **net}
            config = TrainingConfig(**{**BASE_TRAIN, **training, "seed": seed, "progress": False})
            torch.manual_seed(seed)
            policy = build_policy(**net)
            t0 = time.perf_counter()
            losses = train(policy, dataset_of(name), config)
            seconds = time.perf_counter() - t0
            result = evaluate(PolicyController(policy), VALIDATION_SET, processes=args.jobs)
            run = {
                "name": name,
                "seed": seed,
                "network": net,
                "training": training,
                "iterations": len(losses),
                "final_loss": float(np.mean(losses[-20:])),
                "train_seconds": seconds,
                "outcomes": result.outcomes,
                "score": result.score,
                "machine": _machine(),
            }
            if args.batch:
                run["batch"] = args.batch
            results["runs"].append(run)
            results["machine"] = _machine()
            _save_results(results, path)
            policy.save(DATA / "policies" / f"{name}-{seed}.pt", version=0)
            print(f"{name} seed {seed}: {result.score:.2f} ({len(losses)} it, {seconds:.0f} s)")


def _machine() -> str:
    return f"{platform.processor() or platform.machine()}, torch {torch.__version__}, " + (
        f"{torch.backends.cpu.get_cpu_capability()}"
    )


def _row_name(run: dict[str, Any]) -> str:
    return run["name"] + (f" [batch {run['batch']}]" if run.get("batch") else "")


def summarise(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per candidate: per-seed scores, mean, and a bootstrap 95% CI over all episodes."""
    rows = []
    for name in dict.fromkeys(_row_name(r) for r in runs):
        mine = sorted((r for r in runs if _row_name(r) == name), key=lambda r: r["seed"])
        outcomes = [o for r in mine for o in r["outcomes"]]
        lo, hi = score_confidence_interval(outcomes)
        rows.append(
            {
                "name": name,
                "seeds": [r["seed"] for r in mine],
                "scores": [r["score"] for r in mine],
                "mean": float(np.mean([r["score"] for r in mine])),
                "ci95": [lo, hi],
                "train_seconds": float(np.nanmedian([r["train_seconds"] for r in mine])),
                "iterations": mine[0]["iterations"],
            }
        )
    return sorted(rows, key=lambda r: -r["mean"])


def cmd_report(args: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs, machine = _all_runs()
    rows = summarise(runs)
    lines = [
        "# Architecture search — SIMULATION results",
        "",
        f"Dataset: the first {SEARCH_DEMOS} sim_expert demonstrations of `run.py data` (the "
        "same for any --demos of at least that many) on cluttered scenes of training "
        f"shapes (scene seeds {DATA_SEED}+). Score: mean outcome (0–2) on the 20 validation "
        "configurations (training shapes), never the test set. 95% CI: bootstrap over the "
        "episodes of all seeds. Machines: " + machine + " (training is not bit-identical "
        "across CPUs: the same seed can score differently on another machine).",
        "",
        "| rank | candidate | scores per seed | mean | 95% CI | iterations | train s (median) |",
        "|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(rows, 1):
        scores = ", ".join(f"{s:.2f}" for s in r["scores"])
        lines.append(
            f"| {i} | {r['name']} | {scores} (seeds {', '.join(map(str, r['seeds']))}) | "
            f"{r['mean']:.2f} | [{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}] | {r['iterations']} | "
            f"{r['train_seconds']:.0f} |"
        )
    lines += [
        "",
        "Commands: `run.py data`, then a first pass over every candidate with one seed "
        "(`run.py search --seeds 1 --part 0/2` and `--part 1/2` side by side), then a second seed "
        "for the leaders (`run.py search --seeds 2 --only NAME ...`), then `run.py report`.",
        "",
    ]
    (HERE / "results.md").write_text("\n".join(lines))
    fig, ax = plt.subplots(figsize=(8, 0.4 * len(rows) + 1.2))
    ys = np.arange(len(rows))[::-1]
    means = [r["mean"] for r in rows]
    err = np.array([[r["mean"] - r["ci95"][0], r["ci95"][1] - r["mean"]] for r in rows]).T
    ax.barh(ys, means, xerr=err, color="tab:blue", alpha=0.8, capsize=3)
    ax.set_yticks(ys, [r["name"] for r in rows])
    ax.set_xlim(0, 2)
    ax.set_xlabel("validation score (mean outcome of 2), 95% CI — simulation")
    ax.set_title("Architecture search on sim_expert demonstrations")
    fig.tight_layout()
    for ext in ("png", "svg"):
        fig.savefig(HERE / f"scores.{ext}", dpi=110)
    print("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("data")
    p.add_argument("--demos", type=int, default=40)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--noise", type=float, default=0.0, help="DART: rollout's action_noise")
    p = sub.add_parser("search")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--first-seed", type=int, default=0, help="start at seed i instead of 0")
    p.add_argument("--only", nargs="*", choices=list(CANDIDATES))
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--part", default="0/1", help="I/N: every N-th candidate from the I-th")
    p.add_argument("--threads", type=int, default=1)  # 2 oversubscribe a shared 2-core box
    p.add_argument(
        "--batch",
        help="a label for runs to compare with each other only (same machine, same data): "
        "candidates already run elsewhere are run again, into results-BATCH-IofN.json, and "
        "the report gives the batch its own rows",
    )
    sub.add_parser("report")
    args = parser.parse_args()
    {"data": cmd_data, "search": cmd_search, "report": cmd_report}[args.cmd](args)


if __name__ == "__main__":
    main()
