"""The supervisor hierarchy on the test set (SIMULATION results): the three programmatic tiers.

For each tier and each of the 20 test configurations, the tier drives one 100-step episode (its
own roll-out) in the gym env, through the episode loop `ladder sim evaluate` and the roll-outs use
(backend.supervisors.evaluate.drive, so a tier scores here what it scores there), and the script
records:
- the outcome 0/1/2 (backend.sim.outcome, the project's score: 2 needs the goal between the
  fingers with no clutter caught there);
- the wall-clock compute time of every label;
- along the lower tier's roll-out, the next tier up rides along and labels the same states, so
  the disagreement X_{m,m+1} (backend.supervisors.agreement: share of states whose controls
  differ by more than ε̃ = 0.01 in normalised mean squared difference) is measured on the states
  the lower tier visits, as in DAgger when the policy trained on tier m is handed to tier m+1.

Scores come with a 95% confidence interval by the percentile bootstrap over configurations
(10,000 resamples, seeded), and adjacent tiers' score differences with a paired bootstrap CI.

Episodes run in worker processes, one (tier, configuration) per job. Every job is a pure
function of (tier, configuration, seed): supervisors are built fresh with seed = seed + index, so
a parallel run gives the same outcomes and labels as a serial one (timings differ, of course).

    .venv/bin/python experiments/hierarchy/run.py            # all 20, both cores, writes results
    .venv/bin/python experiments/hierarchy/run.py --configs 0 1 2 --processes 1 --no-write
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from backend.learning.evaluation import mean_confidence_interval  # noqa: E402
from backend.sim.limits import T  # noqa: E402
from backend.sim.scenes import TEST_SET  # noqa: E402
from backend.supervisors.agreement import (  # noqa: E402
    EPSILON_TILDE,
    HUMAN_COMPONENTS,
    disagreement,
)
from backend.supervisors.base import Observation, Supervisor, as_label  # noqa: E402
from backend.supervisors.evaluate import drive, env_action, make_env  # noqa: E402
from backend.supervisors.registry import make_supervisor  # noqa: E402
from backend.supervisors.tiers import COST_PER_DEMO, SIMULATED_TIERS  # noqa: E402

HIERARCHY: tuple[str, ...] = ("analytical", "sim_crowd", "sim_expert")
HERE = Path(__file__).resolve().parent
BOOTSTRAP_RESAMPLES = 10_000
WORKER_SEED_STRIDE = 1000


def build(tier: str, seed: int) -> Supervisor:
    """A fresh supervisor of the tier; simulated tiers take the episode's seed."""
    return make_supervisor(tier, seed=seed) if tier in SIMULATED_TIERS else make_supervisor(tier)


@dataclass(frozen=True)
class Job:
    tier: str
    index: int
    worker: int  # which of the tier's simulated people (0 for single-supervisor tiers)
    seed: int
    steps: int
    rider: str | None  # the next tier up, labelling this roll-out's states alongside


def run_episode(job: Job) -> dict[str, Any]:
    """One tier's roll-out from one test configuration, with the next tier riding along."""
    config = TEST_SET[job.index]
    driver = build(job.tier, job.seed)
    rider = build(job.rider, job.seed) if job.rider else None
    controls, rider_controls, ms, cpu_ms = [], [], [], []

    def act(t: int, obs: Observation) -> np.ndarray:
        start, cpu_start = time.perf_counter(), time.process_time()
        control = np.asarray(driver.control(obs), dtype=np.float64)
        ms.append((time.perf_counter() - start) * 1e3)
        cpu_ms.append((time.process_time() - cpu_start) * 1e3)
        if rider is not None:
            # As in DAgger (backend.learning.rollouts): the rider's label keeps the roll-out's
            # own control on what the rider does not correct (a simulated person's gripper).
            label = rider.control(Observation(obs.state.copy(), obs.frame, obs.world))
            rider_controls.append(as_label(rider, label, control))
        controls.append(control)
        return env_action(control)

    # The supervisors were built with the episode's seed: the loop resets none of them.
    env = make_env()
    try:
        outcome = drive(env, config, act, seed=job.seed, steps=job.steps)
    finally:
        env.close()
    return {
        "tier": job.tier,
        "index": job.index,
        "worker": job.worker,
        "config": config.name,
        "outcome": outcome,
        "controls": np.asarray(controls).tolist(),
        "rider": job.rider,
        "rider_controls": np.asarray(rider_controls).tolist() if rider is not None else None,
        "label_ms": ms,
        "label_cpu_ms": cpu_ms,
    }


def _ci(values: np.ndarray, args: argparse.Namespace) -> tuple[float, float]:
    """95% percentile-bootstrap interval of the mean over configurations."""
    return mean_confidence_interval(values, resamples=BOOTSTRAP_RESAMPLES, seed=args.seed)


def summarise(episodes: list[dict[str, Any]], args: argparse.Namespace) -> dict[str, Any]:
    by_tier = {
        tier: sorted((e for e in episodes if e["tier"] == tier), key=lambda e: e["index"])
        for tier in HIERARCHY
    }
    tiers: dict[str, Any] = {}
    indices = sorted({e["index"] for e in episodes})
    for tier, eps in by_tier.items():
        # One value per configuration: the mean over the tier's workers there.
        def per_config(key: str, eps=eps) -> np.ndarray:
            return np.array([np.mean([e[key] for e in eps if e["index"] == i]) for i in indices])

        outcomes = per_config("outcome")
        ms = np.concatenate([e["label_ms"] for e in eps])
        cpu = np.concatenate([e["label_cpu_ms"] for e in eps])
        workers = sorted({e["worker"] for e in eps})
        tiers[tier] = {
            "simulated": tier in SIMULATED_TIERS,
            "cost_per_demo": COST_PER_DEMO[tier],
            "workers_per_config": len(workers),
            "outcomes_by_worker": [
                [e["outcome"] for e in eps if e["worker"] == w] for w in workers
            ],
            "outcomes": outcomes.tolist(),
            "score": float(outcomes.mean()),
            "score_ci95": _ci(outcomes, args),
            "fraction_of_2": float(outcomes.mean() / 2.0),
            "label_ms": {
                "median": float(np.median(ms)),
                "mean": float(np.mean(ms)),
                "p95": float(np.percentile(ms, 95)),
                "max": float(np.max(ms)),
                "labels": int(ms.size),
            },
            "label_cpu_ms": {
                "median": float(np.median(cpu)),
                "mean": float(np.mean(cpu)),
                "p95": float(np.percentile(cpu, 95)),
            },
        }
    pairs: dict[str, Any] = {}
    for lower, upper in zip(HIERARCHY[:-1], HIERARCHY[1:], strict=True):
        eps = [e for e in by_tier[lower] if e["rider_controls"] is not None]
        a = np.concatenate([e["controls"] for e in eps])
        b = np.concatenate([e["rider_controls"] for e in eps])
        gain = np.array(tiers[upper]["outcomes"]) - np.array(tiers[lower]["outcomes"])
        pairs[f"{lower}->{upper}"] = {
            "states": int(a.shape[0]),
            "measured_on": f"states visited by {lower}'s own roll-outs (worker 0)",
            "disagreement": disagreement(a, b),
            "disagreement_corrected": disagreement(a, b, components=HUMAN_COMPONENTS),
            "score_gain": {"mean": float(gain.mean()), "ci95": _ci(gain, args)},
        }
    return {
        "what": "SIMULATION results: the tiers sim_crowd and sim_expert are simulated supervisors",
        "test_set": [c.name for c in TEST_SET],
        "configs": indices,
        "crowd_workers": args.crowd_workers,
        "steps": args.steps,
        "seed": args.seed,
        "epsilon_tilde": EPSILON_TILDE,
        "ci_method": f"percentile bootstrap over configurations, {BOOTSTRAP_RESAMPLES} resamples",
        "timing": f"per label, wall-clock and the process's CPU time, {args.processes} worker "
        f"process(es) on {multiprocessing.cpu_count()} shared CPU core(s), load average "
        f"{os.getloadavg()[0]:.1f} at the end",
        "commit": _commit(),
        "tiers": tiers,
        "adjacent": pairs,
    }


def _commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=ROOT,
            check=True,
            capture_output=True,
            text=True,
        )
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _fmt_ci(ci: list[float] | tuple[float, float]) -> str:
    return f"[{ci[0]:.2f}, {ci[1]:.2f}]"


def report(results: dict[str, Any]) -> str:
    """The figures as Markdown (printed, and written to README.md)."""
    lines = [
        "# Supervisor hierarchy on the test set — SIMULATION results",
        "",
        "`sim_crowd` and `sim_expert` are simulated supervisors (a noisy clutter-aware heuristic "
        "and a physics look-ahead planner); these are not results with people.",
        "",
        f"Configurations: {len(results['configs'])} of the test set, {results['steps']} steps "
        f"each, seed {results['seed']}, commit {results['commit']}. The simulated crowd is "
        f"{results['crowd_workers']} workers (seeds) per configuration, its per-configuration "
        "outcome their mean; analytical and sim_expert are one supervisor each. Outcome 0/1/2 "
        "by `backend.sim.outcome` (2: the goal between the fingers with no clutter caught "
        f"there). 95% CIs: {results['ci_method']}. Time: {results['timing']}.",
        "",
        "| tier | score (0-2) | 95% CI | fraction of 2 | ms per label (wall): median | mean "
        "| p95 | CPU ms per label: median | mean |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for tier, r in results["tiers"].items():
        ms, cpu = r["label_ms"], r["label_cpu_ms"]
        lines.append(
            f"| {tier} | {r['score']:.2f} | {_fmt_ci(r['score_ci95'])} "
            f"| {r['fraction_of_2']:.0%} | {ms['median']:.2f} | {ms['mean']:.2f} "
            f"| {ms['p95']:.2f} | {cpu['median']:.2f} | {cpu['mean']:.2f} |"
        )
    lines += [
        "",
        f"Adjacent tiers. X_{{m,m+1}}: share of states where the two controls differ by more "
        f"than ε̃ = {results['epsilon_tilde']} (mean squared difference in units of the step "
        "bounds, backend/supervisors/agreement.py), on the states the lower tier's own "
        "roll-outs visit, the upper tier labelling them alongside. Score gain: paired over "
        "configurations.",
        "",
        "| pair | states | X: rotation, extension, turntable | X: all 4 components | score gain "
        "| 95% CI |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for pair, r in results["adjacent"].items():
        gain = r["score_gain"]
        lines.append(
            f"| {pair} | {r['states']} | {r['disagreement_corrected']:.2f} "
            f"| {r['disagreement']:.2f} | {gain['mean']:+.2f} | {_fmt_ci(gain['ci95'])} |"
        )
    s = [results["tiers"][t]["score"] for t in HIERARCHY]
    holds = s[0] < s[1] < s[2] and s[2] >= 1.6
    gains_clear = all(r["score_gain"]["ci95"][0] > 0 for r in results["adjacent"].values())
    lines += [
        "",
        f"Target analytical < sim_crowd < sim_expert with sim_expert >= 1.6: "
        f"{s[0]:.2f} < {s[1]:.2f} < {s[2]:.2f}, "
        + ("holds" if holds else "does NOT hold")
        + ("; both gains' 95% CIs exclude 0." if gains_clear else "; a gain's 95% CI includes 0."),
        "",
        "Rotation, extension and turntable are what the labelling page lets people correct, "
        "and so what the simulated people correct (DESIGN.md §3). Their label's gripper is the "
        "roll-out's own control, so here (both riders are simulated people) the gripper never "
        "differs and the all-component X only averages a zero in: a mean over four components "
        "rather than three, hence no higher.",
        "",
        "## The tiers",
        "",
        "- `analytical`: template matching finds the goal; rotate and extend straight at it, "
        "blind to clutter (backend/supervisors/analytical.py).",
        "- `sim_crowd`: judges by eye which table angle leaves the lane to the goal clearest, "
        "turns the turntable there, then reaches in; human-like misjudgement of where objects "
        "are, skipped detours, reaction lag, signal-dependent motor noise and occasional slips "
        "(backend/supervisors/sim_crowd.py). Unlike the paper's people it also uses the "
        "turntable (the labelling page offers it); it holds the gripper as it is.",
        "- `sim_expert`: cross-entropy-method look-ahead over the same family of approaches, "
        "each scored by simulating it on a copy of the physics world; receding horizon, "
        "warm-started, tie-broken toward the by-eye plan (backend/supervisors/sim_expert.py).",
        "",
        "Per-configuration outcomes (crowd: mean of its workers):",
        "",
    ]
    names = results["test_set"]
    lines += ["| config | " + " | ".join(results["tiers"]) + " |"]
    lines += ["| --- |" + " --- |" * len(results["tiers"])]
    for k, i in enumerate(results["configs"]):
        cells = [f"{r['outcomes'][k]:.2g}" for r in results["tiers"].values()]
        lines.append(f"| {names[i]} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Reproduce: `.venv/bin/python experiments/hierarchy/run.py` (writes results.json and "
        "this README.md; about 6 minutes on 2 busy cores).",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", type=int, nargs="*", help="test configuration indices")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=T)
    parser.add_argument(
        "--crowd-workers",
        type=int,
        default=3,
        help="simulated crowd workers (seeds) per configuration; the other tiers have one",
    )
    parser.add_argument("--out", type=Path, default=HERE)
    parser.add_argument("--no-write", action="store_true", help="print only")
    parser.add_argument(
        "--report-only", action="store_true", help="rewrite README.md from OUT/results.json"
    )
    args = parser.parse_args(argv)
    if args.report_only:
        results = json.loads((args.out / "results.json").read_text())
        (args.out / "README.md").write_text(report(results))
        print(report(results))
        return 0
    indices = list(range(len(TEST_SET))) if not args.configs else args.configs
    bad = [i for i in indices if not 0 <= i < len(TEST_SET)]
    if bad:
        parser.error(f"configuration indices must be in 0..{len(TEST_SET) - 1}, got {bad}")
    if args.processes < 1 or args.steps < 1 or args.crowd_workers < 1 or args.seed < 0:
        parser.error("--processes, --steps and --crowd-workers must be positive, --seed >= 0")

    riders = dict(zip(HIERARCHY[:-1], HIERARCHY[1:], strict=True))
    # The costliest jobs first, so both processes finish together.
    # Worker w of a tier on configuration i gets seed + i + WORKER_SEED_STRIDE * w; the next
    # tier up rides along worker 0 only (labelling every crowd roll-out with the expert would
    # triple the cost for the same measurement).
    jobs = [
        Job(
            tier,
            i,
            w,
            args.seed + i + WORKER_SEED_STRIDE * w,
            args.steps,
            riders.get(tier) if w == 0 else None,
        )
        for tier in reversed(HIERARCHY)
        for w in range(args.crowd_workers if tier == "sim_crowd" else 1)
        for i in indices
    ]
    start = time.perf_counter()
    if args.processes == 1:
        episodes = [run_episode(j) for j in jobs]
    else:
        with multiprocessing.get_context("spawn").Pool(args.processes) as pool:
            episodes = []
            for e in pool.imap_unordered(run_episode, jobs):
                episodes.append(e)
                print(f"  {e['tier']:>10} {e['config']}: {e['outcome']}", file=sys.stderr)
    elapsed = time.perf_counter() - start
    results = summarise(episodes, args)
    results["wall_s"] = elapsed
    text = report(results)
    print(text)
    print(f"({elapsed:.0f} s)", file=sys.stderr)
    if not args.no_write:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
        (args.out / "README.md").write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
