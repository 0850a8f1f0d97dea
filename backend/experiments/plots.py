"""The paper's experiments as figures (PNG and SVG), all marked as simulation results."""

from __future__ import annotations

from pathlib import Path
from typing import Any

TITLE_NOTE = "SIMULATION, simulated supervisors"


def _figure():
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    return plt


def _save(fig, out: Path, stem: str) -> list[Path]:
    paths = []
    for ext in ("png", "svg"):
        path = out / f"{stem}.{ext}"
        # No date in the SVG: a rerun on the same results writes the same file.
        metadata = {"Date": None} if ext == "svg" else {}
        fig.savefig(path, dpi=120, bbox_inches="tight", metadata=metadata)
        paths.append(path)
    return paths


def scores_vs_cost(results: dict[str, Any], out: Path) -> list[Path]:
    """Score against cumulative cost for every condition, 95% bands (the paper's headline)."""
    plt = _figure()
    fig, ax = plt.subplots(figsize=(8, 5))
    for i, c in enumerate(results["conditions"]):
        costs = [p["cost"] for p in c["curve"]]
        mean = [p["score_mean"] for p in c["curve"]]
        lo = [p["score_ci95"][0] for p in c["curve"]]
        hi = [p["score_ci95"][1] for p in c["curve"]]
        # ten colours, then the same ten dashed: no two conditions drawn alike
        style = {"linestyle": ("-", "--", ":")[i // 10 % 3], "color": f"C{i % 10}"}
        (line,) = ax.plot(costs, mean, marker="o", markersize=3, label=c["name"], **style)
        ax.fill_between(costs, lo, hi, color=line.get_color(), alpha=0.12, linewidth=0)
    ax.set_xscale("symlog", linthresh=0.1)
    ax.set_xlabel("cumulative supervision cost (paper units; symlog)")
    ax.set_ylabel("test-set score (mean outcome, 0–2)")
    ax.set_ylim(-0.05, 2.05)
    ax.set_title(f"Score vs cost, preset {results['preset']} — {TITLE_NOTE}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    paths = _save(fig, out, "scores_vs_cost")
    plt.close(fig)
    return paths


def final_scores(results: dict[str, Any], out: Path) -> list[Path]:
    """Bars: each condition's final score with its 95% interval."""
    plt = _figure()
    conditions = results["conditions"]
    fig, ax = plt.subplots(figsize=(9, 4.5))
    means = [c["score_mean"] for c in conditions]
    errors = [
        [m - c["score_ci95"][0] for m, c in zip(means, conditions, strict=True)],
        [c["score_ci95"][1] - m for m, c in zip(means, conditions, strict=True)],
    ]
    ax.bar(range(len(conditions)), means, yerr=errors, capsize=4, color="#4c72b0")
    ax.set_xticks(range(len(conditions)))
    ax.set_xticklabels(
        [f"{c['name']}\n(cost {c['cost_mean']:.3g})" for c in conditions],
        rotation=35,
        ha="right",
        fontsize=7,
    )
    ax.set_ylabel("test-set score (0–2), 95% CI")
    ax.set_ylim(0, 2.05)
    ax.set_title(f"Final scores, preset {results['preset']} — {TITLE_NOTE}")
    ax.grid(axis="y", alpha=0.3)
    paths = _save(fig, out, "scores")
    plt.close(fig)
    return paths


def cost_to_reach(results: dict[str, Any], out: Path) -> list[Path]:
    """Cost to reach expert-only's score, as a ratio of expert-only's cost, 95% intervals;
    conditions that never reach it are drawn as such."""
    plt = _figure()
    reach = results["cost_to_reach_expert_only"]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    if not reach:
        ax.text(0.5, 0.5, "no expert_only runs yet", ha="center", transform=ax.transAxes)
    top = max([2.0] + [x for r in reach for x in [r["ratio"], *r["ratio_ci95"]] if x is not None])
    for i, r in enumerate(reach):
        lo, hi = r["ratio_ci95"]
        if r["ratio"] is None:
            ax.text(i, 0.05, "not\nreached", ha="center", fontsize=7, color="#c44e52")
            continue
        ax.bar(i, r["ratio"], color="#55a868")
        ax.plot([i, i], [lo, top if hi is None else hi], color="black", linewidth=1)
        if hi is None:
            ax.text(i, top, "↑ not reached", ha="center", va="bottom", fontsize=6)
    ax.axhline(1.0, color="grey", linestyle="--", linewidth=1)
    ax.axhline(0.4, color="#c44e52", linestyle=":", linewidth=1)
    ax.text(len(reach) - 0.5, 0.42, "40% (the paper's claim)", fontsize=7, ha="right")
    ax.set_xticks(range(len(reach)))
    ax.set_xticklabels([r["name"] for r in reach], rotation=35, ha="right", fontsize=7)
    ax.set_ylabel("cost to reach expert-only's score / expert-only's cost")
    target = f"{reach[0]['target_score']:.2f}" if reach else "?"
    ax.set_title(f"Cost to reach expert-only's score ({target}) — {TITLE_NOTE}", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    paths = _save(fig, out, "cost_to_reach")
    plt.close(fig)
    return paths


def all_plots(results: dict[str, Any], out: Path) -> list[Path]:
    return scores_vs_cost(results, out) + final_scores(results, out) + cost_to_reach(results, out)
