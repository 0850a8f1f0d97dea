"""The dashboard's plots, drawn server-side with matplotlib into SVG (no charting code in the page).

Pure functions of plain data, so they are easy to test and cache. Matplotlib's object API (a
Figure per call, no pyplot state) is safe to use from the server's request threads.
"""

from __future__ import annotations

import io
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta

import matplotlib

matplotlib.use("Agg")  # no display; must precede any backend import

from matplotlib.backends.backend_svg import FigureCanvasSVG  # noqa: E402
from matplotlib.dates import AutoDateLocator, ConciseDateFormatter  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from backend.supervisors.tiers import SIMULATED_TIERS, TIERS, Tier  # noqa: E402

TIER_COLOURS = {
    Tier.analytical: "#6c8ebf",
    Tier.sim_crowd: "#f4b183",
    Tier.crowd: "#e07b39",
    Tier.sim_expert: "#b4a7d6",
    Tier.expert: "#7b4fa6",
}
TOTAL_COLOUR = "#1d2330"
# The time axis spans at least this long: charges seconds apart would otherwise get sub-second
# ticks ("21.5 22.0") instead of clock times.
MIN_TIME_SPAN = timedelta(minutes=10)


def tier_label(tier: str) -> str:
    """A tier's name as shown: simulated tiers say so (DESIGN.md §2)."""
    return f"{tier} (simulated)" if tier in SIMULATED_TIERS else tier


def plain(text: str) -> str:
    """Text shown literally: matplotlib would read $...$ as mathematics."""
    return text.replace("$", r"\$")


def _figure(width: float = 6.4, height: float = 3.6) -> Figure:
    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasSVG(fig)
    return fig


def _svg(fig: Figure) -> bytes:
    buffer = io.BytesIO()
    # Text as <text>, not outlines: readable by screen readers and findable on the page.
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        fig.savefig(buffer, format="svg", metadata={"Date": None})  # no timestamp: stable bytes
    return buffer.getvalue()


def _legend_outside(ax, title: str = "") -> None:
    """The legend beside the plot, where it can cover no point or line; a title, wrapped."""
    ax.legend(
        loc="upper left",
        bbox_to_anchor=(1.02, 1.0),
        borderaxespad=0,
        fontsize=8,
        frameon=False,
        title=textwrap.fill(plain(title), 44) if title else None,
        title_fontsize=7,
        alignment="left",
    )


def _empty(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="#5b6475")
    ax.set_xticks([])
    ax.set_yticks([])


@dataclass(frozen=True)
class ScorePoint:
    policy_version: int
    tier: str
    round: int
    cumulative_cost: float
    score: float


@dataclass(frozen=True)
class ReferenceCurve:
    """An offline condition's curve from a results.json of `ladder experiment paper`."""

    name: str
    seeds: int
    costs: tuple[float, ...]
    scores: tuple[float, ...]
    lows: tuple[float, ...]
    highs: tuple[float, ...]


REFERENCE_COLOURS = ("#55a868", "#c44e52", "#8172b2", "#937860")


def score_vs_cost_svg(
    title: str,
    points: Sequence[ScorePoint],
    reference: Sequence[ReferenceCurve] = (),
    reference_note: str = "",
) -> bytes:
    """The paper's headline plot: test-set score (0-2) against cumulative supervision cost;
    with `reference`, offline curves (dashed, 95% bands) behind the live run's points."""
    fig = _figure(7.2 if reference else 6.4)
    ax = fig.add_subplot()
    ax.set_title(plain(title), fontsize=11, loc="left")
    if not points and not reference:
        _empty(
            ax, "No policy evaluated yet" + (f"\n({plain(reference_note)})" * bool(reference_note))
        )
        return _svg(fig)
    for curve, colour in zip(reference, REFERENCE_COLOURS * len(reference), strict=False):
        ax.fill_between(curve.costs, curve.lows, curve.highs, color=colour, alpha=0.12, lw=0)
        ax.plot(
            curve.costs,
            curve.scores,
            color=colour,
            linestyle="--",
            linewidth=1.2,
            zorder=1,
            label=plain(f"offline {curve.name} (simulation, {curve.seeds} seeds)"),
        )
    xs = [p.cumulative_cost for p in points]
    ys = [p.score for p in points]
    ax.plot(xs, ys, color="#9aa3b2", linewidth=1.2, zorder=1)
    for tier in TIERS:
        sel = [p for p in points if p.tier == tier]
        if sel:
            ax.scatter(
                [p.cumulative_cost for p in sel],
                [p.score for p in sel],
                color=TIER_COLOURS[tier],
                edgecolor="white",
                s=46,
                zorder=2,
                label=tier_label(tier),
            )
    ax.set_ylabel("score (mean outcome, 0-2)")
    ax.set_ylim(-0.05, 2.05)
    if reference:
        # Offline costs span 0.01 to hundreds: a live run's first rounds stay visible.
        ax.set_xscale("symlog", linthresh=0.1)
        ax.set_xlabel("cumulative cost (paper units, symlog)")
    else:
        ax.set_xlabel("cumulative cost (paper units)")
    ax.set_xlim(left=0)
    ax.grid(alpha=0.3)
    _legend_outside(ax, title=reference_note)
    return _svg(fig)


@dataclass(frozen=True)
class Charge:
    at: datetime
    tier: str
    amount: float


def cost_over_time_svg(title: str, charges: Sequence[Charge]) -> bytes:
    """Cumulative cost over time, one step line per tier and the total."""
    fig = _figure()
    ax = fig.add_subplot()
    ax.set_title(plain(title), fontsize=11, loc="left")
    if not charges:
        _empty(ax, "Nothing charged yet")
        return _svg(fig)
    ordered = sorted(charges, key=lambda c: c.at)
    times = [c.at for c in ordered]
    total = 0.0
    totals = []
    for c in ordered:
        total += c.amount
        totals.append(total)
    for tier in TIERS:
        running = 0.0
        xs, ys = [], []
        for c in ordered:
            if c.tier == tier:
                running += c.amount
                xs.append(c.at)
                ys.append(running)
        if xs:
            ax.step(xs, ys, where="post", color=TIER_COLOURS[tier], label=tier_label(tier))
    ax.step(times, totals, where="post", color=TOTAL_COLOUR, linewidth=2, label="total")
    ax.set_ylabel("cumulative cost")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    _legend_outside(ax)
    if times[-1] - times[0] < MIN_TIME_SPAN:
        # A little room before the first charge, so its step does not sit on the axis.
        ax.set_xlim(times[0] - MIN_TIME_SPAN / 20, times[0] + MIN_TIME_SPAN)
    locator = AutoDateLocator()
    ax.xaxis.set_major_locator(locator)
    ax.xaxis.set_major_formatter(ConciseDateFormatter(locator))
    ax.set_xlabel("time (UTC)")
    return _svg(fig)


def labels_svg(by_tier: dict[str, int], by_person: Sequence[tuple[str, str, int]]) -> bytes:
    """Labels per tier (left) and per person, coloured by the tier they count for (right)."""
    fig = _figure(6.4, 3.6)
    left, right = fig.subplots(1, 2, width_ratios=[1, 1.3])
    tiers = [t for t in TIERS if by_tier.get(t)]
    if tiers:
        left.barh(
            [tier_label(t) for t in tiers],
            [by_tier[t] for t in tiers],
            color=[TIER_COLOURS[t] for t in tiers],
        )
        left.invert_yaxis()
        left.set_xlabel("labels")
    else:
        _empty(left, "No labels yet")
    left.set_title("per tier", fontsize=10, loc="left")
    if by_person:
        names = [plain(name) for name, _, _ in by_person]
        right.barh(
            range(len(names)),
            [n for _, _, n in by_person],
            color=[TIER_COLOURS.get(t, "#999") for _, t, _ in by_person],
        )
        right.set_yticks(range(len(names)), labels=names, fontsize=8)
        right.invert_yaxis()
        right.set_xlabel("labels")
    else:
        _empty(right, "No one has labelled yet")
    right.set_title("per person", fontsize=10, loc="left")
    return _svg(fig)
