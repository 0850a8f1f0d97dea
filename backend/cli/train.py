"""`ladder train`: one hierarchical-DAgger run, offline, with the programmatic tiers.

    ladder train --tiers analytical:100,sim_crowd:120,sim_expert:100 --strategy transfer_agree \
        --out runs/demo

writes runs/demo/policy.pt (the final policy) and runs/demo/history.json, rewritten after every
round: {"rounds": [{"tier", "round", "demos", "labels", "loss", "cumulative_cost",
"policy_version", ...}, ...], "spec": {...}}. Progress goes to stderr.

Every run setting is a flag generated from the run specification (backend.learning.spec.RunSpec:
the same fields, defaults and help as `POST /api/v1/runs`), so offline and online runs train
alike; a setting that does not validate is one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import types
import typing
from enum import Enum
from pathlib import Path
from typing import Any

from pydantic import ValidationError
from pydantic.fields import FieldInfo

from backend.learning.spec import RunSpec
from backend.supervisors.tiers import HUMAN_TIERS, PROGRAMMATIC_TIERS

# Fields whose flag takes a compact text form rather than JSON or a scalar.
TIERS_HELP = (
    "the hierarchy, cheapest first: tier:demos[:cost_per_demo],... with tiers from "
    f"{', '.join(PROGRAMMATIC_TIERS)}"
)
# Older spellings of some flags, still accepted.
ALIASES: dict[str, tuple[str, ...]] = {
    "learning_rate": ("--lr",),
    "max_rounds_per_tier": ("--max-rounds",),
}
# Online-only settings (the worker's evaluation); the other fields all have flags.
NOT_FLAGS: frozenset[str] = frozenset({"eval_configs"})


def parse_tiers(spec: str) -> list[dict[str, Any]]:
    """'analytical:100,sim_crowd:120:0.2' -> [{"tier", "demos"[, "cost_per_demo"]}, ...]
    (the values are checked by RunSpec)."""
    tiers = []
    for item in (part.strip() for part in spec.split(",")):
        fields = item.split(":")
        if not item or not 2 <= len(fields) <= 3:
            raise ValueError(f"bad tier {item!r} in --tiers: expected tier:demos[:cost_per_demo]")
        _programmatic(fields[0])
        tiers.append(dict(zip(("tier", "demos", "cost_per_demo"), fields, strict=False)))
    return tiers


def parse_clutter(spec: str) -> list[str]:
    """'2-6' -> ['2', '6']; '4' -> ['4', '4'] (the values are checked by RunSpec)."""
    parts = spec.split("-")
    if not 1 <= len(parts) <= 2:
        raise ValueError(f"--clutter must be LO-HI, got {spec!r}")
    return [parts[0], parts[-1]]


def _json(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"expected JSON, got {text!r}: {exc}") from None


def parse_routes(spec: str) -> list[str]:
    """'analytical,sim_crowd' -> ['analytical', 'sim_crowd'] (checked by RunSpec)."""
    return [_programmatic(part.strip()) for part in spec.split(",") if part.strip()]


def _programmatic(tier: str) -> str:
    if tier in HUMAN_TIERS:
        raise ValueError(
            f"tier {tier!r} is labelled by people through the web app; ladder train "
            f"runs the programmatic tiers {', '.join(PROGRAMMATIC_TIERS)}"
        )
    return tier


PARSERS: dict[str, Any] = {
    "tiers": parse_tiers,
    "clutter": parse_clutter,
    "supervisors": _json,
    "routes": parse_routes,
}
METAVARS: dict[str, str] = {
    "tiers": "TIER:DEMOS,...",
    "clutter": "LO-HI",
    "supervisors": "JSON",
    "routes": "TIER,...",
}


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _optional(annotation: Any) -> tuple[Any, bool]:
    """(the type inside `X | None`, whether None is allowed)."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return args[0], len(args) < len(typing.get_args(annotation))
    return annotation, False


def add_spec_flags(parser: argparse.ArgumentParser) -> None:
    """One flag per RunSpec field, with its default and description as the help. Values are
    kept as text here and converted and checked by RunSpec (spec_from_args), so the flags and
    the REST body validate alike."""
    for name, info in RunSpec.model_fields.items():
        if name in NOT_FLAGS:
            continue
        flags = (flag(name), *ALIASES.get(name, ()))
        kind, nullable = _optional(info.annotation)
        text = TIERS_HELP if name == "tiers" else (info.description or name)
        default = _shown_default(info)
        if default is not None:
            text += f" (default: {default})"
        options: dict[str, Any] = {"dest": name, "default": argparse.SUPPRESS, "help": text}
        if kind is bool:
            parser.add_argument(*flags, action=argparse.BooleanOptionalAction, **options)
            continue
        if name in PARSERS:  # parsed in spec_from_args: argparse's own errors are two lines
            options["metavar"] = METAVARS[name]
        elif isinstance(kind, type) and issubclass(kind, Enum):
            options["metavar"] = "{" + ",".join(m.value for m in kind) + "}"
        else:
            options["metavar"] = {int: "N", float: "X"}.get(kind, "TEXT")
        if info.is_required() and name != "name":  # the name defaults to --out's folder name
            options["required"] = True
        parser.add_argument(*flags, **options)


def _shown_default(info: FieldInfo) -> str | None:
    if info.is_required():
        return None
    default = info.get_default(call_default_factory=True)
    if isinstance(default, Enum):
        return str(default.value)
    if isinstance(default, tuple):
        return "-".join(map(str, default))
    if isinstance(default, list) and not default:
        return "none"
    return "none" if default is None else str(default)


def spec_from_args(args: argparse.Namespace) -> RunSpec:
    """The RunSpec the given flags make; ValueError of one line naming the flag otherwise."""
    given: dict[str, Any] = {}
    for name, info in RunSpec.model_fields.items():
        if not hasattr(args, name):
            continue
        value = getattr(args, name)
        if name in PARSERS:
            value = PARSERS[name](value)
        elif _optional(info.annotation)[1] and value.lower() in ("none", "null"):
            value = None
        given[name] = value
    given.setdefault("name", args.out.name or "ladder train")
    try:
        return RunSpec.model_validate(given)
    except ValidationError as exc:
        raise ValueError(one_line(exc)) from None


def one_line(exc: ValidationError) -> str:
    """A RunSpec's validation errors as one line, each led by the flag it is about."""
    parts = []
    for error in exc.errors(include_url=False, include_input=False):
        where = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in error["loc"][1:])
        lead = f"{flag(str(error['loc'][0]))}{where}: " if error["loc"] else ""
        parts.append(lead + error["msg"].removeprefix("Value error, "))
    return "; ".join(parts)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train",
        help="run hierarchical DAgger offline with programmatic supervisors",
        description=__doc__.splitlines()[0],
    )
    add_spec_flags(parser)
    parser.add_argument(
        "--out", required=True, type=Path, help="folder for policy.pt, history.json"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from backend.learning.dagger import run_offline

    spec = spec_from_args(args)
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)

    def save_history(loop, record) -> None:
        write_history(out / "history.json", spec, loop.history)

    # The run's own supervisors and untrained policy, reseeded from its seed (RunSpec).
    policy, history = run_offline(spec, progress=not args.quiet, on_round=save_history)
    version = history[-1].policy_version if history else 0
    policy.save(out / "policy.pt", version=version, extra={"spec": spec.model_dump(mode="json")})
    write_history(out / "history.json", spec, history)
    if not args.quiet:
        cost = history[-1].cumulative_cost if history else 0.0
        print(
            f"ladder train: {len(history)} rounds, cost {cost:.3f}, policy v{version} -> "
            f"{out / 'policy.pt'}",
            file=sys.stderr,
        )
    return 0


def write_history(path: Path, spec: RunSpec, history: list) -> None:
    payload = {
        "rounds": [record.to_dict() for record in history],
        "spec": spec.model_dump(mode="json"),
    }
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2) + "\n")
    tmp.replace(path)  # a reader mid-run sees the previous round's history, never half of one
