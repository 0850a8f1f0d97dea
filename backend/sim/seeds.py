"""Seeds: one unsigned 32-bit range for every seed in Ladder (a run's, a roll-out's, a tier's).

numpy's SeedSequence states, gymnasium's `reset(seed=)` and the simulated tiers all take
non-negative integers, and 32 bits are what SeedSequence.generate_state hands out, so a seed is
an integer in [0, MAX_SEED] wherever it lives: in a run's settings, a plan, a database column
(wide enough to hold it unchanged) or a supervisor. Nothing folds a seed into another range.
"""

from __future__ import annotations

import numpy as np

SEED_BITS = 32
MAX_SEED = 2**SEED_BITS - 1


def check_seed(seed: object, what: str = "seed") -> int:
    """`seed` as an int in [0, MAX_SEED]; ValueError naming `what` otherwise."""
    if (
        isinstance(seed, bool)
        or not isinstance(seed, int | np.integer)
        or not 0 <= seed <= MAX_SEED
    ):
        raise ValueError(f"{what} must be an integer in [0, {MAX_SEED}], got {seed!r}")
    return int(seed)


def derive_seed(*entropy: int) -> int:
    """A seed in [0, MAX_SEED] drawn from non-negative integers (a run's seed, a round, an index):
    the same inputs give the same seed, different ones independent-looking seeds."""
    return int(np.random.SeedSequence([int(e) for e in entropy]).generate_state(1, np.uint32)[0])
