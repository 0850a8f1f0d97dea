"""`ladder dataset export`: a run's labelled dataset written to disk, in the formats the REST
API streams (GET /api/v1/runs/{id}/dataset): jsonl, npz, or lerobot (a LeRobot v3.0 dataset
folder, loadable by lerobot's LeRobotDataset; backend.db.lerobot).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

from backend.cli._database import open_database

FORMATS = ("jsonl", "npz", "lerobot")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("dataset", help="export a run's labelled dataset")
    sub = parser.add_subparsers(dest="dataset_command", required=True, metavar="ACTION")
    export = sub.add_parser(
        "export",
        help="write a run's labels with their frames: jsonl, npz or lerobot (LeRobot v3.0)",
    )
    # Checked by cmd_export, not argparse, so that bad values get one line and exit status 2.
    export.add_argument("--run", required=True, metavar="N", help="the run's id")
    export.add_argument("--format", default="jsonl", help=f"{', '.join(FORMATS)} (default jsonl)")
    export.add_argument("--tier", default=None, help="one tier only (default: all tiers)")
    export.add_argument(
        "--out",
        required=True,
        type=Path,
        help="the file to write (jsonl, npz), or the folder (lerobot); must not exist yet "
        "(an empty folder is fine for lerobot)",
    )
    export.set_defaults(func=cmd_export)


def cmd_export(args: argparse.Namespace) -> int:
    if args.format not in FORMATS:
        raise ValueError(f"--format must be one of {', '.join(FORMATS)}, got {args.format!r}")
    try:
        run_id = int(args.run)
    except ValueError:
        raise ValueError(f"--run must be a run id (a whole number), got {args.run!r}") from None
    out: Path = args.out
    if args.format == "lerobot":
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise ValueError(f"--out {out} exists and is not an empty folder")
    elif out.exists():
        raise ValueError(f"--out {out} exists already")
    if not out.parent.is_dir():
        raise ValueError(f"--out {out}: the folder {out.parent} does not exist")

    from backend.db.datasets import DatasetQuery, jsonl_chunks, npz_chunks
    from backend.db.errors import NotFound
    from backend.db.frames import FrameStore

    settings, db = open_database()
    try:
        try:
            query = DatasetQuery(db, run_id, args.tier)
        except NotFound as exc:
            raise ValueError(str(exc)) from None
        store = FrameStore(settings.frames_dir)
        # Written beside the target and renamed at the end: a failed export leaves nothing
        # that looks like a dataset.
        partial = out.with_name(f".{out.name}.partial-{os.getpid()}")
        try:
            if args.format == "lerobot":
                from backend.db.lerobot import lerobot_members, write_directory

                size = write_directory(lerobot_members(query, store), partial)
                if out.exists():
                    out.rmdir()  # empty, checked above
            else:
                from backend.api.routers.labelling import frame_url

                chunks = (
                    jsonl_chunks(query, frame_url)
                    if args.format == "jsonl"
                    else npz_chunks(query, store)
                )
                size = 0
                with partial.open("xb") as f:
                    for chunk in chunks:
                        f.write(chunk)
                        size += len(chunk)
            partial.rename(out)
        finally:
            if partial.is_dir():
                shutil.rmtree(partial)
            elif partial.exists():
                partial.unlink()
    finally:
        db.dispose()
    print(
        f"exported run {run_id} ({args.tier or 'all tiers'}): {query.count} labels, "
        f"{size / 1e6:.1f} MB, {args.format}, to {out}",
        file=sys.stderr,
    )
    return 0
