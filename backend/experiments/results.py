"""The paper's experiments, summarised: results.json, results.md and the figures' numbers.

Intervals (95%):
- a score's: the project's percentile bootstrap of the mean outcome
  (backend.learning.evaluation.score_confidence_interval) over the test-set episodes of all
  the condition's seeds, as the other experiment tables report theirs;
- the cost to reach expert-only's score: a percentile bootstrap over seeds (the condition's and
  expert-only's, each resampled by scipy.stats.bootstrap), since that cost is a property of a
  whole curve.

Every number is a simulation result with simulated supervisors (analytical, sim_crowd,
sim_expert), on the test set (held-out shapes), which is used for reporting only.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np

from backend.experiments.conditions import CONDITION_NAMES, EXPERT_ONLY
from backend.learning.evaluation import score_confidence_interval
from backend.sim.scenes import TEST_SET
from backend.supervisors.tiers import COST_PER_DEMO, cost_per_label

LABEL = (
    "SIMULATION results: every label comes from a simulated supervisor (analytical, sim_crowd, "
    "sim_expert), not from people; scores are on the held-out test set, used for reporting only."
)
RESAMPLES = 2000


def _ci(outcomes: list[int]) -> list[float]:
    lo, hi = score_confidence_interval(outcomes)
    return [round(lo, 4), round(hi, 4)]


def summarise_condition(name: str, runs: list[dict[str, Any]]) -> dict[str, Any]:
    """One condition's entry of results.json from its finished seeds."""
    runs = sorted(runs, key=lambda r: r["seed_index"])
    spec = runs[0]["spec"]
    n_rounds = min(len(r["rounds"]) for r in runs)
    curve = []
    for k in range(n_rounds):
        at = [r["rounds"][k] for r in runs]
        curve.append(
            {
                "round": k + 1,
                "tier": at[0]["record"]["tier"],
                "cost": float(np.mean([a["record"]["cumulative_cost"] for a in at])),
                "score_mean": float(np.mean([a["score"] for a in at])),
                "score_ci95": _ci([o for a in at for o in a["outcomes"]]),
            }
        )
    entry = {
        "name": name,
        "tiers": [
            {
                "tier": t["tier"],
                "demos": t["demos"],
                "cost_per_demo": t["cost_per_demo"]
                if t.get("cost_per_demo") is not None
                else COST_PER_DEMO[t["tier"]],
            }
            for t in spec["tiers"]
        ],
        # One tier switches nothing: no strategy.
        "strategy": spec["strategy"] if len(spec["tiers"]) > 1 else None,
        "network": spec["network"],
        "seeds": [r["seed"] for r in runs],
        "scores": [r["score"] for r in runs],
        "score_mean": float(np.mean([r["score"] for r in runs])),
        "score_ci95": _ci([o for r in runs for o in r["outcomes"]]),
        "cost_mean": float(np.mean([r["cost"] for r in runs])),
        "seconds_mean": float(np.mean([r["seconds"] for r in runs])),
        "curve": curve,
        "_per_seed": [
            [(a["record"]["cumulative_cost"], a["score"]) for a in r["rounds"]] for r in runs
        ],
    }
    per_state = per_state_summary(runs)
    if per_state is not None:
        entry["per_state"] = per_state
    return entry


def per_state_summary(runs: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Where a per-state condition's labels went, pooled over its seeds and rounds: states
    visited and labelled, labels bought and their cost per tier (means over seeds), and each
    pair's misses and false alarms on the audited states (scored before they were learnt
    from). None for a condition that labels whole roll-outs."""
    records = [a["record"] for r in runs for a in r["rounds"] if a["record"].get("routing")]
    if not records:
        return None
    bought: dict[str, float] = {}
    pairs: dict[str, dict[str, int]] = {}
    for rec in records:
        for tier, n in (rec.get("bought") or {}).items():
            bought[tier] = bought.get(tier, 0) + n / len(runs)
        for pair in rec["routing"].get("pairs", []):
            pooled = pairs.setdefault(
                pair["pair"], {"positives": 0, "misses": 0, "negatives": 0, "false_alarms": 0}
            )
            for key in pooled:
                pooled[key] += pair[key]
    for pooled in pairs.values():
        pooled["miss_rate"] = (
            pooled["misses"] / pooled["positives"] if pooled["positives"] else None
        )
        pooled["false_alarm_rate"] = (
            pooled["false_alarms"] / pooled["negatives"] if pooled["negatives"] else None
        )
    return {
        "visited": sum(rec["routing"]["visited"] for rec in records) / len(runs),
        "labelled": sum(rec["routing"]["labelled"] for rec in records) / len(runs),
        "bought": bought,
        "cost_by_tier": {t: n * cost_per_label(t) for t, n in bought.items()},
        "pairs": pairs,
    }


def first_cost_reaching(costs: np.ndarray, scores: np.ndarray, target: float) -> float:
    """The cumulative cost at which a (mean) curve first reaches `target`; inf if never."""
    reached = np.nonzero(scores >= target - 1e-9)[0]
    return float(costs[reached[0]]) if reached.size else math.inf


def _mean_curve(per_seed: list[list[tuple[float, float]]], pick: np.ndarray):
    n = min(len(per_seed[i]) for i in pick)
    costs = np.mean([[c for c, _ in per_seed[i][:n]] for i in pick], axis=0)
    scores = np.mean([[s for _, s in per_seed[i][:n]] for i in pick], axis=0)
    return costs, scores


def resampled_ratios(entry: dict[str, Any], expert: dict[str, Any], *, seed: int = 0) -> np.ndarray:
    """Cost-to-reach ratios (`entry`'s cost at expert-only's final score over expert-only's cost)
    of RESAMPLES bootstrap resamples of both conditions' seeds; inf where not reached."""
    from scipy.stats import bootstrap  # scipy.stats takes a while to import: only when asked

    curves = (entry["_per_seed"], expert["_per_seed"])

    def ratio(mine: np.ndarray, theirs: np.ndarray) -> float:
        e_costs, e_scores = _mean_curve(curves[1], theirs.astype(int))
        c, s = _mean_curve(curves[0], mine.astype(int))
        return first_cost_reaching(c, s, float(e_scores[-1])) / float(e_costs[-1])

    # scipy resamples samples of two or more: a condition with one seed keeps it every time.
    drawn = [k for k, c in enumerate(curves) if len(c) > 1]
    if not drawn:
        return np.full(RESAMPLES, ratio(np.zeros(1), np.zeros(1)))

    def statistic(*picks: np.ndarray) -> float:
        chosen = [np.zeros(1)] * 2
        for k, pick in zip(drawn, picks, strict=True):
            chosen[k] = pick
        return ratio(*chosen)

    with warnings.catch_warnings():
        # scipy's own interval interpolates, and inf - inf is nan: it warns, and is not used.
        warnings.simplefilter("ignore", RuntimeWarning)
        result = bootstrap(
            tuple(np.arange(len(curves[k])) for k in drawn),
            statistic,
            n_resamples=RESAMPLES,
            vectorized=False,
            paired=False,
            method="percentile",
            rng=np.random.default_rng(seed),
        )
    return np.asarray(result.bootstrap_distribution, dtype=np.float64)


def cost_to_reach(
    entry: dict[str, Any], expert: dict[str, Any], *, seed: int = 0
) -> dict[str, Any]:
    """Where `entry`'s mean curve first reaches expert-only's final mean score, as a cost and as
    a ratio of expert-only's cost, with bootstrap intervals over seeds (inf: not reached)."""
    target = expert["score_mean"]
    costs, scores = _mean_curve(entry["_per_seed"], np.arange(len(entry["_per_seed"])))
    cost = first_cost_reaching(costs, scores, target)
    replicates = resampled_ratios(entry, expert, seed=seed)
    # No interpolation: a quantile among "not reached" (inf) replicates is inf, not nan.
    lo, hi = np.quantile(replicates, [0.025, 0.975], method="inverted_cdf")
    reference = expert["cost_mean"]

    def finite(x: float) -> float | None:  # JSON has no infinity: null means "not reached"
        return None if not math.isfinite(x) else round(float(x), 4)

    return {
        "name": entry["name"],
        "target_score": round(target, 4),
        "expert_only_cost": reference,
        "cost": finite(cost),
        "ratio": finite(cost / reference),
        "ratio_ci95": [finite(lo), finite(hi)],
        "reached_in_resamples": float(np.mean(np.isfinite(replicates))),
    }


def summarise(
    finished: list[dict[str, Any]], *, preset: str, command: str, machine: dict[str, Any]
) -> dict[str, Any]:
    """results.json's content from every finished (condition, seed)."""
    by_name: dict[str, list[dict[str, Any]]] = {}
    for run in finished:
        by_name.setdefault(run["condition"], []).append(run)
    entries = [summarise_condition(n, by_name[n]) for n in CONDITION_NAMES if n in by_name]
    expert = next((e for e in entries if e["name"] == EXPERT_ONLY), None)
    reach = (
        [cost_to_reach(e, expert) for e in entries if e["name"] != EXPERT_ONLY] if expert else []
    )
    for e in entries:
        del e["_per_seed"]
    eval_configs = {r["spec"]["eval_configs"] for r in finished}
    return {
        "label": LABEL,
        "preset": preset,
        "command": command,
        "machine": machine,
        "machines": sorted({f"{r['machine']['host']}: {r['machine']['cpu']}" for r in finished}),
        "test_configurations": sorted(eval_configs),
        "test_set_size": len(TEST_SET),
        "conditions": entries,
        "cost_to_reach_expert_only": reach,
    }


def _share(part: int, whole: int) -> str:
    return f"{part}/{whole} ({part / whole:.0%})" if whole else f"{part}/0"


def _interval(ci: list[float | None]) -> str:
    lo, hi = ("not reached" if x is None else f"{x:.2f}" for x in ci)
    return f"[{lo}, {hi}]"


def markdown(results: dict[str, Any]) -> str:
    """results.md: the table, the cost-to-reach table, the command and the machine."""
    m = results["machine"]
    configs = ", ".join(str(n) for n in results["test_configurations"])
    lines = [
        f"# The paper's experiments, preset `{results['preset']}` — SIMULATION results",
        "",
        results["label"],
        "",
        f"Score: mean outcome (0–2) on the first {configs} of the {results['test_set_size']} "
        "test configurations, after the last round; mean over seeds. 95% CI: bootstrap over "
        "the episodes of all seeds. Cost: cumulative, in the paper's units (analytical 0.01, "
        "crowd 0.1, expert 1.0 per demonstration).",
        "",
        "| condition | tiers (demos) | strategy | network | seeds | scores per seed | mean | "
        "95% CI | cost | s per seed |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in results["conditions"]:
        tiers = " → ".join(f"{t['tier']} {t['demos']}" for t in c["tiers"])
        lo, hi = c["score_ci95"]
        strategy = c["strategy"] or "—"
        lines.append(
            f"| {c['name']} | {tiers} | {strategy} | {c['network']} | {len(c['seeds'])} | "
            + ", ".join(f"{s:.2f}" for s in c["scores"])
            + f" | {c['score_mean']:.2f} | [{lo:.2f}, {hi:.2f}] | {c['cost_mean']:.3g} | "
            f"{c['seconds_mean']:.0f} |"
        )
    if results["cost_to_reach_expert_only"]:
        target = results["cost_to_reach_expert_only"][0]["target_score"]
        reference = results["cost_to_reach_expert_only"][0]["expert_only_cost"]
        lines += [
            "",
            f"## Cost to reach expert-only's score ({target:.2f} at cost {reference:.3g})",
            "",
            "The cumulative cost at which a condition's mean curve first reaches expert-only's "
            "final mean score, as a ratio of expert-only's cost (below 1: cheaper). 95% CI: "
            "bootstrap over seeds; 'not reached' where the resampled curve never gets there.",
            "",
            "| condition | cost | ratio | 95% CI of the ratio | reached in resamples |",
            "|---|---|---|---|---|",
        ]
        for r in results["cost_to_reach_expert_only"]:
            cost = "not reached" if r["cost"] is None else f"{r['cost']:.3g}"
            ratio = "—" if r["ratio"] is None else f"{r['ratio']:.2f}"
            lines.append(
                f"| {r['name']} | {cost} | {ratio} | {_interval(r['ratio_ci95'])} | "
                f"{r['reached_in_resamples']:.0%} |"
            )
    per_state = [c for c in results["conditions"] if c.get("per_state")]
    if per_state:
        lines += [
            "",
            "## Labels per state: where the labels and the money went",
            "",
            "Means over seeds of the states visited and labelled, the labels bought per tier and "
            "their cost (audits and the overlap sample included); misses (a disagreement sent to "
            "the cheaper tier) and false alarms of each pair, pooled over seeds and rounds, on "
            "the audited states, each scored before the models learnt from it.",
            "",
            "| condition | visited | labelled | bought (cost) per tier "
            "| pair: misses, false alarms |",
            "|---|---|---|---|---|",
        ]
        for c in per_state:
            ps = c["per_state"]
            bought = ", ".join(
                f"{t} {n:.0f} ({ps['cost_by_tier'][t]:.3g})" for t, n in ps["bought"].items()
            )
            pairs = (
                "; ".join(
                    f"{name}: {_share(p['misses'], p['positives'])}, "
                    f"{_share(p['false_alarms'], p['negatives'])}"
                    for name, p in ps["pairs"].items()
                )
                or "—"
            )
            lines.append(
                f"| {c['name']} | {ps['visited']:.0f} | {ps['labelled']:.0f} | {bought} | {pairs} |"
            )
    lines += [
        "",
        f"Command: `{results['command']}`",
        "",
        f"Machine: {m['cpu']} ({m['cores']} cores, torch {m['torch']}, CPU path "
        f"{m['torch_cpu_capability']}); flags in results.json.",
        "",
        "Plots: `scores_vs_cost.png`/`.svg` (score against cumulative cost, bands: 95% CI), "
        "`scores.png`/`.svg` (final scores), `cost_to_reach.png`/`.svg`.",
        "",
    ]
    return "\n".join(lines)
