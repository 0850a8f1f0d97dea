"""The tiers of the supervisor hierarchy and their default costs: the one place they are defined.

Costs are per 100-step demonstration, in the paper's units (DESIGN.md §2); a label costs
cost_per_demo / T. Runs may override them.
"""

from enum import StrEnum

from backend.sim.limits import T


class Tier(StrEnum):
    """One supervisor kind in the hierarchy, in order of cost; the value is what is stored."""

    analytical = "analytical"
    sim_crowd = "sim_crowd"
    sim_expert = "sim_expert"
    crowd = "crowd"
    expert = "expert"


PROGRAMMATIC_TIERS: tuple[Tier, ...] = (Tier.analytical, Tier.sim_crowd, Tier.sim_expert)
HUMAN_TIERS: tuple[Tier, ...] = (Tier.crowd, Tier.expert)
TIERS: tuple[Tier, ...] = PROGRAMMATIC_TIERS + HUMAN_TIERS

COST_PER_DEMO: dict[Tier, float] = {
    Tier.analytical: 0.01,
    Tier.sim_crowd: 0.1,
    Tier.crowd: 0.1,
    Tier.sim_expert: 1.0,
    Tier.expert: 1.0,
}

# Simulated tiers are named as such wherever results are shown (DESIGN.md §2).
SIMULATED_TIERS: frozenset[Tier] = frozenset({Tier.sim_crowd, Tier.sim_expert})


def cost_per_label(tier: str, cost_per_demo: float | None = None) -> float:
    """Cost of one label of a tier (a demonstration is T labels)."""
    return (COST_PER_DEMO[tier] if cost_per_demo is None else cost_per_demo) / T


def validate_tier(tier: str) -> str:
    if tier not in TIERS:
        raise ValueError(f"unknown tier {tier!r}; expected one of {', '.join(TIERS)}")
    return tier
