"""Dataset export speed, size and memory: LeRobot v3.0 (folder and streamed tar) beside NPZ.

    .venv/bin/python benchmarks/dataset_export.py [--labels 10000,2000] [--reps 3] [--scenes 10]

For each size, a temporary SQLite database (migrated as `ladder migrate` does) gets a run of
labels/100 roll-outs of 100 real simulator frames each (random actions), labelled by the
analytical tier. Only --scenes roll-outs are simulated and rendered (a shared 2-core machine
renders slowly); the others repeat their frames as new roll-outs, frame rows and labels, so the
export reads, embeds and counts every label's PNG all the same (the content-addressed store keeps
one file per distinct PNG, so its page cache is warmer than with all-distinct frames).

Each export then runs in a fresh child process, so that its peak resident memory (ru_maxrss)
is the export's own: `lerobot-dir` is what `ladder dataset export --format lerobot` does (files
into a folder), `lerobot-tar` the bytes GET ...?format=lerobot streams (drained, not kept), `npz`
the existing NPZ stream for comparison, and `baseline` a child that only imports and opens the
database. Prints medians over --reps of seconds, labels/s, MB written and peak MB; memory that
does not grow from the smaller size to the larger is the streaming bound at work. Noisy on a
shared machine: compare rows of one run with each other.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

MODES = ("baseline", "lerobot-dir", "lerobot-tar", "npz")


def build_run(url: str, frames_dir: Path, labels: int, scenes: int) -> int:
    """A run with labels/100 analytical-labelled roll-outs of real frames; its id."""
    import numpy as np

    from backend.db.frames import FrameStore
    from backend.db.labelling import record_programmatic_labels
    from backend.db.migrate import upgrade
    from backend.db.rollouts import create_rollout
    from backend.db.runs import create_run
    from backend.db.schemas import FrameIn, RunCreate
    from backend.db.session import Database
    from backend.sim.env import GraspInClutterEnv
    from backend.sim.limits import T, denormalise_action

    upgrade(url)
    db, store = Database(url), FrameStore(frames_dir)
    rollouts = labels // T
    with db.session() as session:
        run_id = create_run(
            session,
            RunCreate(name="export benchmark", tiers=[{"tier": "analytical", "demos": rollouts}]),
        ).id
    env = GraspInClutterEnv()
    simulated: list[tuple[list, list]] = []
    for seed in range(rollouts):
        if seed >= scenes:
            frames, controls = simulated[seed % scenes]
        else:
            obs, _ = env.reset(seed=seed)
            rng = np.random.default_rng(seed)
            frames, controls = [], []
            for _ in range(T):
                action = rng.uniform(-1, 1, 4)
                control = denormalise_action(action).tolist()
                frames.append(FrameIn(obs["image"].copy(), obs["state"].tolist(), control))
                controls.append(control)
                obs, *_ = env.step(action.astype(np.float32))
            simulated.append((frames, controls))
        with db.session() as session:
            rollout = create_rollout(session, run_id, 0, None, frames, store, seed=seed)
            record_programmatic_labels(
                session, run_id, rollout.id, "analytical", controls, f"bench:{seed}"
            )
    env.close()
    db.dispose()
    return run_id


def child(mode: str, url: str, frames_dir: str, run_id: int, out: str) -> None:
    """One export in this (fresh) process; prints {seconds, bytes, peak_mb} as JSON."""
    from backend.db.datasets import DatasetQuery, npz_chunks
    from backend.db.frames import FrameStore
    from backend.db.lerobot import lerobot_members, tar_chunks, write_directory
    from backend.db.session import Database

    db, store = Database(url), FrameStore(frames_dir)
    t0 = time.perf_counter()
    query = DatasetQuery(db, run_id)
    size = 0
    if mode == "lerobot-dir":
        size = write_directory(lerobot_members(query, store), Path(out))
    elif mode == "lerobot-tar":
        size = sum(len(c) for c in tar_chunks(lerobot_members(query, store), top="ds"))
    elif mode == "npz":
        size = sum(len(c) for c in npz_chunks(query, store))
    seconds = time.perf_counter() - t0
    db.dispose()
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kB
    print(json.dumps({"seconds": seconds, "bytes": size, "peak_mb": peak_mb}))


def run_child(mode: str, url: str, frames_dir: Path, run_id: int, out: Path) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    done = subprocess.run(
        [sys.executable, __file__, "--child", mode, url, str(frames_dir), str(run_id), str(out)],
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        mode, url, frames_dir, run_id, out = sys.argv[2:7]
        child(mode, url, frames_dir, int(run_id), out)
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--labels", default="10000,2000", help="run sizes (multiples of 100)")
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--scenes", type=int, default=10, help="roll-outs simulated per run")
    args = parser.parse_args()
    sizes = [int(x) for x in args.labels.split(",")]
    print(f"{'labels':>7} {'export':<12} {'seconds':>8} {'labels/s':>9} {'MB':>8} {'peak MB':>8}")
    for labels in sizes:
        with tempfile.TemporaryDirectory(prefix="ladder-export-bench-") as tmp:
            tmp_path = Path(tmp)
            url = f"sqlite:///{tmp_path / 'ladder.db'}"
            t0 = time.perf_counter()
            run_id = build_run(url, tmp_path / "frames", labels, args.scenes)
            print(f"# built {labels} labels in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
            for mode in MODES:
                results = [
                    run_child(mode, url, tmp_path / "frames", run_id, tmp_path / "out")
                    for _ in range(args.reps)
                ]
                seconds = statistics.median(r["seconds"] for r in results)
                mb = statistics.median(r["bytes"] for r in results) / 1e6
                peak = statistics.median(r["peak_mb"] for r in results)
                rate = f"{labels / seconds:9,.0f}" if mode != "baseline" else f"{'-':>9}"
                row = f"{labels:>7} {mode:<12} {seconds:8.2f} {rate} {mb:8.1f} {peak:8.0f}"
                print(row, flush=True)


if __name__ == "__main__":
    main()
