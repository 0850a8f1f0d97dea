"""One run specification: every setting of a hierarchical-DAgger run, typed and validated once.

`RunSpec` is at once the `POST /api/v1/runs` body, the run's stored settings (backend.db.runs),
the configuration `HierarchicalDAgger` runs with (offline and in the worker) and, generated from
its fields, the `ladder train` flags (backend.cli.train). Its defaults are the only defaults:
offline and online runs train alike unless told otherwise. A spec that validates can run, so
what the worker meets later is a bug (retried), never a bad setting.

Settings that used to travel in `options` are first-class fields; an `options` object is still
accepted for compatibility and its keys are validated as the fields they name.
"""

from __future__ import annotations

from enum import StrEnum
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

# Not the networks nor the training (torch): validating a run specification needs neither,
# and the API, the CLI and the worker's start import this (1.5 s of import saved each).
from backend.learning.architecture import DEFAULT_NETWORK, KeypointArchitecture, Network
from backend.learning.training_config import DEFAULT_LR, LOSSES, OPTIMIZERS, TrainingConfig
from backend.sim.scenes import TEST_P_IN_CORRIDOR, TEST_SET, TRAINING_CLUTTER
from backend.sim.seeds import MAX_SEED
from backend.sim.shapes import SHAPE_SETS
from backend.supervisors.agreement import EPSILON_TILDE
from backend.supervisors.tiers import (
    COST_PER_DEMO,
    HUMAN_TIERS,
    PROGRAMMATIC_TIERS,
    TIERS,
    Tier,
)

if TYPE_CHECKING:
    from backend.learning.policy import Policy
    from backend.supervisors.base import Supervisor


class Strategy(StrEnum):
    """How hierarchical DAgger switches tiers (DESIGN.md §3)."""

    aggregate = "aggregate"
    transfer = "transfer"
    transfer_agree = "transfer_agree"


class Optimizer(StrEnum):
    adam = "adam"
    sgd = "sgd"  # momentum SGD, the paper's


class Loss(StrEnum):
    l2 = "l2"  # squared error, the paper's surrogate
    l1 = "l1"  # absolute error


ShapeSet = StrEnum("ShapeSet", {name: name for name in SHAPE_SETS})  # type: ignore[misc]
# The enums name what the layers below define; they must not drift apart.
assert {o.value for o in Optimizer} == set(OPTIMIZERS)
assert {x.value for x in Loss} == set(LOSSES)

# Settings a run may change while it goes on (an admin's PATCH of the budget).
MUTABLE_FIELDS: frozenset[str] = frozenset({"budget"})
MAX_CLUTTER = 16
# The training defaults are TrainingConfig's (one definition); the spec names them as fields.
_TRAINING = TrainingConfig()


class InvalidRunSpec(ValueError):
    """A run's settings do not validate: final, retrying cannot help (unlike a bug in a job)."""


class TierSetting(BaseModel):
    """One level of the hierarchy: a tier, its cap on demonstrations, its cost per demonstration."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    tier: Tier
    demos: int = Field(ge=1, le=1_000_000, description="cap on this tier's demonstrations")
    cost_per_demo: float | None = Field(
        default=None,
        ge=0,
        le=1e9,
        allow_inf_nan=False,
        description="overrides the tier's default cost per demonstration for this run",
    )

    @property
    def cost(self) -> float:
        """Cost of one demonstration (a roll-out labelled in full) of this tier."""
        return COST_PER_DEMO[self.tier] if self.cost_per_demo is None else self.cost_per_demo


class RunSpec(BaseModel):
    """A run's settings. Missing optional settings take these defaults (the only defaults)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # -- the run and its hierarchy ---------------------------------------------------------------
    name: str = Field(
        min_length=1, max_length=200, pattern=r"^[^\x00-\x1f\x7f]+$", description="the run's name"
    )
    tiers: list[TierSetting] = Field(
        min_length=1,
        max_length=len(TIERS),
        description="the hierarchy, cheapest first, each tier at most once",
    )
    strategy: Strategy = Field(
        default=Strategy.transfer_agree, description="how the dataset changes on moving up a tier"
    )
    epsilon: float = Field(
        default=0.05,
        ge=0,
        le=1e6,
        allow_inf_nan=False,
        description="move up a tier once the round's loss against it is <= this",
    )
    eps_agree: float = Field(
        default=EPSILON_TILDE,
        ge=0,
        le=1e6,
        allow_inf_nan=False,
        description="transfer_agree's ε̃: the new tier agrees with the policy within this",
    )
    max_rounds_per_tier: int = Field(default=10, ge=1, le=10_000, description="K: rounds a tier")
    rollouts_per_round: int = Field(
        default=10, ge=1, le=10_000, description="roll-outs (demonstrations) a round"
    )
    beta: float = Field(
        default=0.0,
        ge=0,
        le=1,
        allow_inf_nan=False,
        description="per-step probability of executing the supervisor's control in a roll-out",
    )
    first_round_beta: float | None = Field(
        default=None,
        ge=0,
        le=1,
        allow_inf_nan=False,
        description="β of the run's first round (none: 1 for a programmatic first tier, "
        "which then demonstrates, 0 for people)",
    )
    seed: int = Field(
        default=0,
        ge=0,
        le=MAX_SEED,
        description="seeds the configurations, the tiers' noise, the initial weights, training",
    )
    budget: float | None = Field(
        default=None,
        ge=0,
        le=1e12,
        allow_inf_nan=False,
        description="total cost the run may spend (none: no limit)",
    )
    shapes: ShapeSet = Field(  # type: ignore[valid-type]
        default=ShapeSet("train"),
        description="roll-out configurations are built from this shape set",
    )
    # Like the test set's scenes (every one cluttered, the lane to the goal often blocked), but
    # from training shapes: a policy trained on easier scenes meets the test set unprepared.
    clutter: tuple[int, int] = Field(
        default=TRAINING_CLUTTER, description="clutter objects per roll-out configuration: lo-hi"
    )
    p_in_corridor: float = Field(
        default=TEST_P_IN_CORRIDOR,
        ge=0,
        le=1,
        allow_inf_nan=False,
        description="share of the clutter placed in the lane between the arm and the goal",
    )

    # -- the policy and its training ---------------------------------------------------------------
    network: Network = Field(default=DEFAULT_NETWORK, description="the policy's network")
    members: int | None = Field(
        default=None,
        ge=1,
        le=16,
        description="the keypoint network's independently initialised copies, acting by their "
        f"median (default: {KeypointArchitecture.members}); the paper's network has one",
    )
    epochs: float = Field(
        default=_TRAINING.epochs,
        gt=0,
        le=1e6,
        allow_inf_nan=False,
        description="passes over the dataset a round's training makes, within min/max_iterations",
    )
    min_iterations: int = Field(
        default=_TRAINING.min_iterations,
        ge=1,
        le=10_000_000,
        description="training iterations a round, at least",
    )
    max_iterations: int = Field(
        default=_TRAINING.max_iterations,
        ge=1,
        le=10_000_000,
        description="training iterations a round, at most",
    )
    batch_size: int = Field(
        default=_TRAINING.batch_size, ge=1, le=100_000, description="training batch"
    )
    optimizer: Optimizer = Field(
        default=Optimizer(_TRAINING.optimizer), description="the training optimizer"
    )
    learning_rate: float | None = Field(
        default=_TRAINING.lr,
        gt=0,
        le=10,
        allow_inf_nan=False,
        description="learning rate (none: the optimizer's default, "
        + ", ".join(f"{name} {lr:g}" for name, lr in DEFAULT_LR.items())
        + ")",
    )
    momentum: float = Field(
        default=_TRAINING.momentum, ge=0, lt=1, description="momentum (sgd only)"
    )
    weight_decay: float = Field(
        default=_TRAINING.weight_decay,
        ge=0,
        le=1e3,
        allow_inf_nan=False,
        description="L2 weight decay",
    )
    rotation_weight: float = Field(
        default=_TRAINING.rotation_weight,
        ge=0,
        le=1e6,
        allow_inf_nan=False,
        description="weight of the rotation component in the loss",
    )
    hold_weight: float = Field(
        default=_TRAINING.hold_weight,
        ge=0,
        le=1e6,
        allow_inf_nan=False,
        description="weight of frames labelled all-zero (hold) in the loss",
    )
    loss: Loss = Field(
        default=Loss(_TRAINING.loss),
        description="the training loss per control: l2 (squared error) or l1 (absolute error)",
    )
    shift: int | None = Field(
        default=None,
        ge=0,
        le=16,
        description="the keypoint network's training frames shifted at random by up to this "
        f"many pixels of its input (augmentation; 0: none; default: {_TRAINING.shift}); the "
        "paper's network has none",
    )
    warm_start: bool = Field(
        default=True,
        description="each round continues from the current weights (else from a fresh init)",
    )
    label_until_diverged: int | None = Field(
        default=None,
        ge=1,
        le=10_000,
        description="on-policy rounds (beta < 1): a roll-out's frames count only until the "
        "policy's control has been `divergence` from the tier's label on this many frames in a "
        "row; the states after follow from its mistake (none: every frame counts)",
    )
    divergence: float = Field(
        default=0.25,
        gt=0,
        le=4,
        allow_inf_nan=False,
        description="label_until_diverged's distance: the mean over the compared components of "
        "the squared difference in steps (a full step on one of three components: 0.33)",
    )

    # -- labels per state (backend.learning.routing) -----------------------------------------------
    routes: list[Tier] = Field(
        default_factory=list,
        description="cheaper tiers that label a state in place of the run's tier where a "
        "difference model predicts they agree with it (per-state routing; a one-tier run; "
        "people label in a browser only the frames sent to their tier)",
    )
    overlap_rollouts: int = Field(
        default=2,
        ge=1,
        le=10_000,
        description="routing: the run's first roll-outs, labelled by every tier (each paid), "
        "that the difference models first learn from",
    )
    audit_rate: float = Field(
        default=0.1,
        ge=0,
        le=1,
        allow_inf_nan=False,
        description="routing: share of the routed states also labelled by every tier (paid), "
        "to measure the routing's misses and to learn from",
    )
    max_miss: float = Field(
        default=0.1,
        ge=0,
        lt=1,
        allow_inf_nan=False,
        description="routing: each difference model's threshold misses at most this share of "
        "the disagreements held out of its training",
    )
    miss_confidence: float | None = Field(
        default=None,
        gt=0,
        lt=1,
        allow_inf_nan=False,
        description="routing: set each threshold so that its miss rate on new states is at most "
        "max_miss with this probability (a binomial bound over the held-out disagreements), "
        "not only on the held-out ones; unset: their point quantile",
    )
    gate_rate: float | None = Field(
        default=None,
        gt=0,
        le=1,
        allow_inf_nan=False,
        description="on-policy rounds: label only about this share of the visited states, "
        "where the policy's ensemble members disagree most (needs members >= 2; none: every "
        "state)",
    )
    risk_rate: float | None = Field(
        default=None,
        gt=0,
        le=1,
        allow_inf_nan=False,
        description="on-policy rounds: also label about this share of the visited states, "
        "where a model learnt from the run's roll-outs says the episode is heading for outcome "
        "0 (none: no risk signal)",
    )

    # -- online runs -------------------------------------------------------------------------------
    eval_configs: int = Field(
        default=len(TEST_SET),
        ge=1,
        le=len(TEST_SET),
        description="test-set configurations each policy version is scored on",
    )
    supervisors: dict[Tier, dict[str, Any]] = Field(
        default_factory=dict,
        description="constructor settings per programmatic tier, e.g. "
        '{"sim_expert": {"samples": 4}}',
    )

    # -- validation across fields (each names its field) -----------------------------------------

    @model_validator(mode="before")
    @classmethod
    def _options_are_fields(cls, data: Any) -> Any:
        """`options` (the old place of training settings): each key is validated as its field."""
        if not isinstance(data, dict) or "options" not in data:
            return data
        data = dict(data)
        options = data.pop("options")
        if options is None:
            return data
        if not isinstance(options, dict):
            raise ValueError("options must be an object of run settings")
        for key, value in options.items():
            # An unknown key is reported with the other errors, by name, as extra input.
            if key in data:
                raise ValueError(f"{key} is given twice, as a field and in options")
            data[key] = value
        return data

    @field_validator("tiers")
    @classmethod
    def _distinct_tiers(cls, tiers: list[TierSetting]) -> list[TierSetting]:
        names = [t.tier.value for t in tiers]
        repeated = sorted({n for n in names if names.count(n) > 1})
        if repeated:
            raise ValueError(f"each tier may appear once in a hierarchy; repeated: {repeated}")
        return tiers

    @field_validator("beta")
    @classmethod
    def _beta_needs_a_programmatic_hierarchy(cls, beta: float, info: ValidationInfo) -> float:
        people = [t.tier.value for t in info.data.get("tiers", ()) if t.tier in HUMAN_TIERS]
        if beta > 0 and people:
            raise ValueError(
                f"beta > 0 executes the supervisor's controls during roll-outs, which tier "
                f"{people[0]!r} (people, labelling later) cannot do; use beta = 0"
            )
        return beta

    @field_validator("first_round_beta")
    @classmethod
    def _first_beta_needs_a_programmatic_first_tier(
        cls, beta: float | None, info: ValidationInfo
    ) -> float | None:
        tiers = info.data.get("tiers") or ()
        if tiers and tiers[0].tier in HUMAN_TIERS and (beta or 0.0) > 0:
            raise ValueError(
                f"first_round_beta > 0 needs a programmatic first tier, not {tiers[0].tier.value!r}"
            )
        return beta

    @field_validator("clutter")
    @classmethod
    def _clutter_range(cls, clutter: tuple[int, int]) -> tuple[int, int]:
        lo, hi = clutter
        if not 0 <= lo <= hi <= MAX_CLUTTER:
            raise ValueError(
                f"clutter must be lo-hi with 0 <= lo <= hi <= {MAX_CLUTTER}, got {lo}-{hi}"
            )
        return clutter

    @field_validator("members", "shift")
    @classmethod
    def _of_the_keypoint_network(cls, value: int | None, info: ValidationInfo) -> int | None:
        """members > 1 and shift > 0 are the keypoint network's; the paper's has neither."""
        neutral = {"members": 1, "shift": 0}[info.field_name]
        network = info.data.get("network")
        if value not in (None, neutral) and network is not None and network != Network.KEYPOINT:
            raise ValueError(
                f"{info.field_name} > {neutral} needs the keypoint network, not {network.value!r}"
            )
        return value

    @field_validator("max_iterations")
    @classmethod
    def _iteration_bounds(cls, most: int, info: ValidationInfo) -> int:
        least = info.data.get("min_iterations")
        if least is not None and most < least:
            raise ValueError(f"max_iterations ({most}) must be >= min_iterations ({least})")
        return most

    @field_validator("supervisors")
    @classmethod
    def _supervisors_can_be_built(
        cls, settings: dict[Tier, dict[str, Any]]
    ) -> dict[Tier, dict[str, Any]]:
        from backend.supervisors.registry import make_supervisor

        for tier, kwargs in settings.items():
            if tier not in PROGRAMMATIC_TIERS:
                raise ValueError(f"{tier.value!r} is labelled by people, it has no settings here")
            try:
                make_supervisor(tier.value, **kwargs)
            except (TypeError, ValueError) as exc:  # a setting of the wrong type, say
                raise ValueError(f"{tier.value}: {exc}") from None
        return settings

    @field_validator("routes")
    @classmethod
    def _routes_below_a_single_tier(cls, routes: list[Tier], info: ValidationInfo) -> list[Tier]:
        if not routes:
            return routes
        tiers = info.data.get("tiers") or ()
        if len(tiers) != 1:
            raise ValueError("routes need a one-tier run: its tier is the top of the routing")
        top = tiers[0]
        chain = [*routes, top.tier]
        if len(set(chain)) != len(chain):
            raise ValueError("routes must be distinct tiers other than the run's own")
        costs = [COST_PER_DEMO[t] for t in routes] + [top.cost]
        if any(a >= b for a, b in zip(costs, costs[1:], strict=False)):
            raise ValueError("routes must be cheaper than the run's tier, cheapest first")
        return routes

    @field_validator("gate_rate")
    @classmethod
    def _gate_needs_an_ensemble(cls, rate: float | None, info: ValidationInfo) -> float | None:
        members = info.data.get("members") or KeypointArchitecture.members
        if rate is not None and (info.data.get("network") != Network.KEYPOINT or members < 2):
            raise ValueError(
                "gate_rate measures novelty by the ensemble's spread: it needs the keypoint "
                "network with members >= 2"
            )
        return rate

    # -- what the run is made of ---------------------------------------------------------------

    @property
    def per_state(self) -> bool:
        """Whether states are gated or routed one by one (backend.learning.routing)."""
        return bool(self.routes) or self.gate_rate is not None or self.risk_rate is not None

    @property
    def chain(self) -> tuple[str, ...]:
        """The tiers a state may be labelled by, cheapest first: the routes beneath the run's
        first tier, then that tier."""
        return (*(t.value for t in self.routes), self.tiers[0].tier.value)

    def tier_cost(self, tier: str) -> float:
        """Cost of a demonstration's worth (T labels) of a tier in this run: its setting if it
        is one of the run's tiers, else the tier's default."""
        for t in self.tiers:
            if t.tier == tier:
                return t.cost
        return COST_PER_DEMO[Tier(tier)]

    @property
    def initial_beta(self) -> float:
        """β of the run's very first round. DAgger's first iteration is the supervisor's own
        demonstrations (Ross et al. 2011: β_1 = 1): the untrained policy's roll-outs teach
        little; people cannot drive, so a human first tier starts at 0."""
        if self.first_round_beta is not None:
            return self.first_round_beta
        return 0.0 if self.tiers[0].tier in HUMAN_TIERS else 1.0

    def training(self, seed: int) -> TrainingConfig:
        """How a round retrains the policy, seeded for that round."""
        # Iterations follow the dataset's size (TrainingConfig.iterations_for); warm_start is
        # the loop's (HierarchicalDAgger re-initialises the policy before a cold round).
        return TrainingConfig(
            epochs=self.epochs,
            min_iterations=self.min_iterations,
            max_iterations=self.max_iterations,
            batch_size=self.batch_size,
            optimizer=self.optimizer.value,
            lr=self.learning_rate,
            momentum=self.momentum,
            weight_decay=self.weight_decay,
            rotation_weight=self.rotation_weight,
            hold_weight=self.hold_weight,
            loss=self.loss.value,
            shift=_TRAINING.shift if self.shift is None else self.shift,
            seed=seed,
            progress=False,
        )

    def initial_policy(self, **shape: Any) -> Policy:
        """The run's untrained policy (version 0): its network, initialised from the run's seed
        without disturbing the caller's torch generator. shape: architecture settings beyond
        the run's (an experiment's candidate network)."""

        keypoint = self.network == Network.KEYPOINT and self.members is not None
        settings = {"members": self.members} if keypoint else {}
        return seeded_policy(self.network, self.seed, **settings, **shape)

    def supervisor(self, tier: str, seed: int | None = None) -> Supervisor:
        """A fresh supervisor of a programmatic tier with this run's settings for it, reseeded
        with `seed` (a roll-out's) where it keeps per-episode noise."""
        from backend.supervisors.registry import make_supervisor

        supervisor = make_supervisor(tier, **self.supervisors.get(Tier(tier), {}))
        if seed is not None and hasattr(supervisor, "reset"):
            supervisor.reset(seed=seed)
        return supervisor

    def same_run(self, other: RunSpec) -> bool:
        """Whether `other` is this run's spec, up to what a run may change as it goes."""
        return self.model_dump(exclude=set(MUTABLE_FIELDS)) == other.model_dump(
            exclude=set(MUTABLE_FIELDS)
        )


def seeded_policy(network: Any, seed: int, **settings: Any) -> Policy:
    """build_policy(network, **settings) (a preset or an architecture) initialised from `seed`,
    leaving the caller's torch generator as it was."""
    import torch

    from backend.learning.policy import build_policy

    with torch.random.fork_rng(devices=[]):  # CPU generator only: the networks start on the CPU
        torch.manual_seed(seed)
        return build_policy(network, **settings)
