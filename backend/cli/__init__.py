"""The `ladder` command line.

Each module in COMMANDS adds its commands with `register(subparsers)`, where every leaf parser
sets `func=callable(args) -> int | None`; a new command module is added to that list. Bad input
(a ValueError from the domain, or a bad flag) prints one line and exits with status 2.
"""

from __future__ import annotations

import argparse
import sys

from backend.cli import (
    bots,
    dataset,
    db,
    experiment,
    known_answers,
    marketplace,
    sim,
    train,
    up,
    worker,
)

# The subcommands' modules, in the order `ladder --help` lists them.
COMMANDS = (bots, dataset, db, experiment, known_answers, marketplace, sim, train, up, worker)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ladder", description=__doc__.splitlines()[0])
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS:
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status = args.func(args)
    except ValueError as exc:
        print(f"ladder: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
