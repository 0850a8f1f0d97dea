"""`ladder experiment paper`: the paper's experiments in simulation, with intervals and plots.

    ladder experiment paper --preset smoke|quick|full [--seeds N] [--jobs J] --out DIR
    ladder experiment paper --preset quick --out DIR --ray ADDRESS     # on a Ray cluster
    ladder experiment paper --preset quick --out DIR --report          # files from what is done

Runs every condition of backend.experiments.conditions (analytical_only, expert_only, the
hierarchies, the three switching strategies, three_tier, paper_network) for N seeds, each policy
scored on the test set after every round, and writes to DIR: results.json, results.md, and the
plots scores_vs_cost, scores and cost_to_reach (PNG and SVG). Stopped (Ctrl-C, a crash), the same
command resumes: finished seeds and rounds are not run again. All labels come from simulated
supervisors: the results are simulation results and are labelled so.
"""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import sys
import time
from pathlib import Path

from backend.experiments.conditions import CONDITION_NAMES, PRESETS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "experiment", help="the paper's offline experiments", description=__doc__.splitlines()[0]
    )
    which = parser.add_subparsers(dest="experiment", required=True, metavar="EXPERIMENT")
    paper = which.add_parser(
        "paper",
        help="the paper's conditions, with intervals and plots (simulation)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    paper.add_argument(
        "--preset",
        required=True,
        choices=list(PRESETS),
        help="; ".join(f"{p.name}: {p.about}" for p in PRESETS.values()),
    )
    paper.add_argument("--seeds", type=int, help="seeds per condition (default: the preset's)")
    paper.add_argument(
        "--jobs",
        type=int,
        default=os.cpu_count() or 1,
        help="local processes, one (condition, seed) and one torch thread each "
        "(default: the CPU count)",
    )
    paper.add_argument("--out", required=True, type=Path, help="folder for the results")
    paper.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="send each (condition, seed) to the Ray cluster at ADDRESS ('auto', 'ray://…', "
        "or 'local' for a Ray instance on this machine); needs the [cluster] extra",
    )
    paper.add_argument(
        "--conditions",
        nargs="+",
        metavar="NAME",
        help=f"only these conditions (default: all: {', '.join(CONDITION_NAMES)})",
    )
    paper.add_argument(
        "--report", action="store_true", help="write the files from finished runs; run nothing"
    )
    paper.add_argument("--quiet", action="store_true", help="no progress bar")
    paper.set_defaults(func=run_paper)


def command_line(args: argparse.Namespace, seeds: int) -> str:
    """The command that makes these results (what results.json records)."""
    words = ["ladder", "experiment", "paper", "--preset", args.preset, "--seeds", str(seeds)]
    words += ["--ray", args.ray] if args.ray else ["--jobs", str(args.jobs)]
    if args.conditions:
        words += ["--conditions", *args.conditions]
    return shlex.join([*words, "--out", str(args.out)])


def write_outputs(out: Path, results: dict) -> None:
    import json

    from backend.experiments.plots import all_plots
    from backend.experiments.results import markdown

    tmp = out / "results.json.tmp"
    tmp.write_text(json.dumps(results, indent=1) + "\n")
    tmp.replace(out / "results.json")
    (out / "results.md").write_text(markdown(results))
    all_plots(results, out)


def _stop_on_signals() -> None:
    """Ctrl-C and SIGTERM stop the run (to be resumed), even where the shell that started this
    process ignores SIGINT, as a non-interactive shell does for a background job."""

    def stop(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)


def run_paper(args: argparse.Namespace) -> int:
    from backend.experiments.conditions import preset
    from backend.experiments.results import summarise
    from backend.experiments.runner import (
        LocalPool,
        RayPool,
        finished,
        machine,
        run_tasks,
        tasks_for,
    )

    p = preset(args.preset)
    seeds = p.seeds if args.seeds is None else args.seeds
    if seeds < 1:
        raise ValueError(f"--seeds must be at least 1, got {seeds}")
    if args.jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {args.jobs}")
    for name in args.conditions or ():
        if name not in CONDITION_NAMES:
            raise ValueError(
                f"unknown condition {name!r} in --conditions; expected one of "
                + ", ".join(CONDITION_NAMES)
            )
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    tasks = tasks_for(p, seeds, out, args.conditions)  # refuses a folder of other settings
    stopped = False
    started = time.perf_counter()
    _stop_on_signals()
    if not args.report:
        pool = RayPool(args.ray) if args.ray else LocalPool(min(args.jobs, len(tasks)))
        try:
            run_tasks(tasks, pool, out, progress=not args.quiet)
        except KeyboardInterrupt:
            stopped = True
    wanted = {(t["condition"], t["seed_index"]) for t in tasks}
    done = [r for r in finished(out) if (r["condition"], r["seed_index"]) in wanted]
    results = summarise(done, preset=p.name, command=command_line(args, seeds), machine=machine())
    results["complete"] = len(done) == len(tasks)
    results["runs_done"] = f"{len(done)} of {len(tasks)}"
    write_outputs(out, results)
    print(
        f"{len(done)} of {len(tasks)} (condition, seed) runs done"
        + ("" if args.report else f" in {time.perf_counter() - started:.0f} s")
        + f"; results in {out / 'results.md'} (SIMULATION results)",
        file=sys.stderr,
    )
    if stopped:
        print("stopped: the same command resumes where this run stood", file=sys.stderr)
        return 130
    return 0
