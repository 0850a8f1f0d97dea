"""The paper's experiments as conditions and presets: what `ladder experiment paper` runs.

A condition is a hierarchy (tiers, cheapest first, with their demonstrations at the paper's
scale), a switching strategy and a network; a preset scales every condition's demonstrations by
one factor (so their proportions stay), and says how many seeds, how many roll-outs a round and
how long a round trains. Every tier is simulated (analytical, sim_crowd, sim_expert): the results
are simulation results with simulated supervisors, and say so.

Each tier gives all its demonstrations (ε = 0: a tier is never left early), so every seed of a
condition spends the same cost at the same round and the curves of its seeds line up point for
point. Costs per demonstration are the tiers' own (backend.supervisors.tiers), not retyped here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from backend.learning.spec import RunSpec
from backend.sim.scenes import TEST_SET

# β after a tier's first round: each step of an on-policy roll-out executes the (simulated)
# tier's control with this probability. Chosen on the validation set for this learner
# (experiments/targets, dagger_defaults.md: DAgger from sim_expert at β 0 scored 0.00 and 0.20,
# at β 0.9 1.30; at β 0 the on-policy labels' "pull back and turn" undo what it learnt, and the
# quick preset's expert_only fell from 1.65 to 0.20 on its first on-policy round). Every tier
# here is simulated and can drive; people labelling in a browser afterwards could not (β 0).
BETA = 0.9
SEED_BASE = 5000  # run seeds 5000, 5001, ...: apart from issue 10's 3000+ and the demo run's


@dataclass(frozen=True)
class Condition:
    """One condition at the paper's scale: (tier, demonstrations) cheapest first."""

    name: str
    tiers: tuple[tuple[str, int], ...]
    strategy: str = "transfer_agree"  # RunSpec's default
    network: str | None = None  # None: RunSpec's default network
    about: str = ""
    # RunSpec settings of its own (per-state labelling: backend.learning.routing); a count of
    # roll-outs among them (overlap_rollouts) is at the paper's scale, like the demonstrations.
    settings: tuple[tuple[str, Any], ...] = ()


_AE = (("analytical", 100), ("sim_expert", 60))
_AC = (("analytical", 100), ("sim_crowd", 60))
_E = (("sim_expert", 160),)
# Novelty (the spread of 3 members, acting by their median) picks a fifth of the states, risk
# (a model of P(outcome 0) learnt from the run's roll-outs) a tenth: at most 30% labelled.
_ENSEMBLE = (("members", 3),)
_GATED = (*_ENSEMBLE, ("gate_rate", 0.2), ("risk_rate", 0.1))
_ROUTED = (("routes", ("analytical", "sim_crowd")), ("overlap_rollouts", 20), ("audit_rate", 0.1))
SCALED_SETTINGS = frozenset({"overlap_rollouts"})

CONDITIONS: tuple[Condition, ...] = (
    Condition("analytical_only", (("analytical", 160),), about="the cheapest tier alone"),
    Condition("expert_only", (("sim_expert", 160),), about="the costliest tier alone"),
    Condition("hierarchy_analytical_expert", _AE, about="analytical, then the expert"),
    Condition("crowd_only", (("sim_crowd", 160),), about="the simulated crowd alone"),
    Condition("hierarchy_analytical_crowd", _AC, about="analytical, then the crowd"),
    Condition("strategy_aggregate", _AE, "aggregate", about="keep all data on moving up"),
    Condition("strategy_transfer", _AE, "transfer", about="keep only the weights"),
    Condition(
        "strategy_transfer_agree", _AE, "transfer_agree", about="weights + agreeing controls"
    ),
    Condition(
        "three_tier",
        (("analytical", 100), ("sim_crowd", 120), ("sim_expert", 100)),
        about="analytical, crowd, expert",
    ),
    Condition("paper_network", _AE, network="paper", about="the hierarchy, the paper's network"),
    # Labels per state (issue 15): the expert's 160 roll-outs, each state gated (labelled only
    # where the policy's ensemble is unsure or the episode looks headed for failure) and/or
    # routed (to the cheapest tier predicted to agree with the expert there). Rates and audit
    # share are set a priori, not tuned.
    Condition("gated", _E, about="the expert on the states the gate picks", settings=_GATED),
    Condition("routed", _E, about="each state to the cheapest tier", settings=_ROUTED),
    Condition("routed_gated", _E, about="gated, then routed", settings=_GATED + _ROUTED),
    # gated's control: its ensemble, every state labelled
    Condition("expert_ensemble", _E, about="expert_only, 3 members", settings=_ENSEMBLE),
)
CONDITION_NAMES: tuple[str, ...] = tuple(c.name for c in CONDITIONS)
EXPERT_ONLY = "expert_only"  # the reference of the cost-to-reach figure


@dataclass(frozen=True)
class Preset:
    """How big: demonstrations x `scale` (rounded, at least 1), seeds, rounds, training."""

    name: str
    scale: float
    seeds: int
    rollouts_per_round: int
    eval_configs: int  # the first N test configurations (all 20 but in the smoke)
    training: dict[str, Any] = field(default_factory=dict)  # RunSpec training fields
    paper_training: dict[str, Any] = field(default_factory=dict)  # paper_network's, on top
    supervisors: dict[str, Any] = field(default_factory=dict)  # RunSpec.supervisors
    about: str = ""


# The paper network's own rate (fan-in scaled Adam, as experiments/architecture ran it).
_PAPER_LR = {"learning_rate": 6.25e-5}

PRESETS: dict[str, Preset] = {
    # A check of the whole pipeline, in the tests: not a result. One or two demonstrations a
    # tier, two test configurations, a few batches a round.
    "smoke": Preset(
        "smoke",
        scale=1 / 100,
        seeds=1,
        rollouts_per_round=2,
        eval_configs=2,
        training={"min_iterations": 3, "max_iterations": 3, "batch_size": 16},
        paper_training={**_PAPER_LR, "min_iterations": 1, "max_iterations": 1},
        about="checks the runner end to end in the tests; its numbers mean nothing",
    ),
    # The paper's proportions at a tenth of its demonstrations, 3 seeds, RunSpec's training
    # rule (the learner's; a fixed 60 batches a round, before, left every policy near 0).
    "quick": Preset(
        "quick",
        scale=1 / 10,
        seeds=3,
        rollouts_per_round=6,
        eval_configs=len(TEST_SET),
        paper_training={**_PAPER_LR, "min_iterations": 15, "max_iterations": 15},
        about="the paper's proportions at 1/10 of its demonstrations, 3 seeds",
    ),
    # The paper's counts, RunSpec's training defaults, 5 seeds: hours on 2 cores.
    "full": Preset(
        "full",
        scale=1.0,
        seeds=5,
        rollouts_per_round=10,
        eval_configs=len(TEST_SET),
        paper_training={**_PAPER_LR, "min_iterations": 300, "max_iterations": 300},
        about="the paper's demonstrations per tier, 5 seeds",
    ),
}


def condition(name: str) -> Condition:
    for c in CONDITIONS:
        if c.name == name:
            return c
    raise ValueError(f"unknown condition {name!r}; expected one of {', '.join(CONDITION_NAMES)}")


def preset(name: str) -> Preset:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {', '.join(PRESETS)}")
    return PRESETS[name]


def scaled_demos(demos: int, scale: float) -> int:
    return max(1, round(demos * scale))


def run_spec(c: Condition, p: Preset, seed_index: int) -> RunSpec:
    """The RunSpec of one (condition, seed) at a preset's scale: the loop's settings, validated."""
    settings: dict[str, Any] = {
        "name": f"{c.name}-{p.name}-{seed_index}",
        "tiers": [{"tier": t, "demos": scaled_demos(n, p.scale)} for t, n in c.tiers],
        "strategy": c.strategy,
        "epsilon": 0.0,  # every tier gives all its demonstrations: the paper's counts
        "max_rounds_per_tier": 10_000,
        "rollouts_per_round": p.rollouts_per_round,
        "beta": BETA,
        "seed": SEED_BASE + seed_index,
        "eval_configs": p.eval_configs,
        **p.training,
    }
    for key, value in c.settings:
        settings[key] = scaled_demos(value, p.scale) if key in SCALED_SETTINGS else value
    if c.network is not None:
        settings["network"] = c.network
        settings.update(p.paper_training)
    if p.supervisors:
        settings["supervisors"] = p.supervisors
    return RunSpec(**settings)


def planned_rounds(spec: RunSpec) -> int:
    """Rounds the run will take (ε = 0: each tier in rounds of rollouts_per_round)."""
    return sum(math.ceil(t.demos / spec.rollouts_per_round) for t in spec.tiers)
