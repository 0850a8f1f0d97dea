"""Offline curves beside live runs: a committed results.json of `ladder experiment paper`.

The setting `LADDER_REFERENCE_RESULTS` names the file. A live run's score-vs-cost plot then also
draws the offline conditions of the same hierarchy (people's tiers matched to their simulated
stand-ins: crowd to sim_crowd, expert to sim_expert), and expert_only, the paper's reference,
as dashed mean curves with their 95% bands, labelled as simulation results.

The file is read again only when it changes (modification time and size). A missing or malformed
file never fails a plot: the plot is drawn without the curves and says why, and the server logs it.
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from backend.api.plots import ReferenceCurve
from backend.experiments.conditions import EXPERT_ONLY
from backend.supervisors.tiers import Tier

log = logging.getLogger("ladder.api")

# A human tier's simulated stand-in.
STAND_IN = {Tier.crowd: Tier.sim_crowd, Tier.expert: Tier.sim_expert}
MOST_CURVES = 2  # the run's own hierarchy's best match, and expert_only


@dataclass(frozen=True)
class Reference:
    """A results file's conditions as curves, or why there are none."""

    stamp: str  # changes when the file does (part of the plot cache's key)
    preset: str | None = None
    conditions: tuple[dict[str, Any], ...] = ()
    curves: dict[str, ReferenceCurve] | None = None
    problem: str | None = None


_lock = threading.Lock()
_loaded: dict[str, Reference] = {}


def _curve(condition: dict[str, Any]) -> ReferenceCurve:
    points = condition["curve"]
    if not isinstance(points, list) or not points:
        raise ValueError(f"condition {condition.get('name')!r} has no curve")
    return ReferenceCurve(
        name=str(condition["name"]),
        seeds=len(condition.get("seeds", [])),
        costs=tuple(float(p["cost"]) for p in points),
        scores=tuple(float(p["score_mean"]) for p in points),
        lows=tuple(float(p["score_ci95"][0]) for p in points),
        highs=tuple(float(p["score_ci95"][1]) for p in points),
    )


def load(path: Path | None) -> Reference | None:
    """The reference results at `path` (None: no setting), read once per version of the file."""
    if path is None:
        return None
    try:
        stat = path.stat()
    except OSError as exc:
        log.warning("reference results %s: %s", path, exc.strerror or exc)
        return Reference(stamp="missing", problem=f"reference results {path.name} not found")
    stamp = f"{stat.st_mtime_ns}.{stat.st_size}"
    with _lock:
        cached = _loaded.get(str(path))
        if cached is not None and cached.stamp == stamp:
            return cached
    try:
        data = json.loads(path.read_text())
        conditions = tuple(data["conditions"])
        curves = {str(c["name"]): _curve(c) for c in conditions}
        reference = Reference(
            stamp=stamp, preset=str(data.get("preset")), conditions=conditions, curves=curves
        )
    except (OSError, ValueError, KeyError, TypeError, IndexError) as exc:
        log.warning("reference results %s are unreadable: %s", path, exc)
        reference = Reference(stamp=stamp, problem=f"reference results {path.name} unreadable")
    with _lock:
        _loaded[str(path)] = reference
    return reference


def curves_for(
    reference: Reference, tiers: list[str], strategy: str
) -> tuple[list[ReferenceCurve], str]:
    """The offline curves to draw beside a run of these tiers and strategy, and the note."""
    if reference.curves is None:
        return [], reference.problem or ""
    wanted = [STAND_IN.get(t, t) for t in tiers]
    same = [
        c for c in reference.conditions if [t.get("tier") for t in c.get("tiers", [])] == wanted
    ]
    # The same strategy and the default network first (a single tier has no strategy).
    same.sort(
        key=lambda c: (c.get("strategy") not in (None, strategy), c.get("network") == "paper")
    )
    names = [c["name"] for c in same[: MOST_CURVES - 1]]
    if EXPERT_ONLY in reference.curves and EXPERT_ONLY not in names:
        names.append(EXPERT_ONLY)
    note = (
        f"dashed: offline SIMULATION results (simulated supervisors), preset "
        f"{reference.preset}; bands: 95% CI"
    )
    return [reference.curves[n] for n in names], note
