"""Every table, as SQLAlchemy 2 models: the schema. A change goes through an Alembic revision
(`ladder migrate`). The modules that read and write a table (db/known_answers.py, db/online.py,
db/reviews.py, db/throttle.py, db/unsure.py, db/marketplaces.py, ...) import its model from here.

people ─< assignments >─ label_tasks >─ rollouts >─ runs
                │                           │
              labels >── frames ────────────┘        cost_ledger (append-only) >─ runs
runs ─< policy_versions ─< evaluations               jobs (the worker's queue) >─ runs
known_answer_responses >─ known_answers ── frames (a practice frame's rollout_id is NULL)

Enumerated columns hold a StrEnum's values (Enum(native_enum=False): VARCHAR, read back as the
enum) with CHECK constraints where the value set is closed (adding a value is a small migration).
Controls and states are JSON lists of 4 floats in limits.CONTROL_NAMES order, physical units.
"""

from __future__ import annotations

from datetime import datetime
from enum import StrEnum
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    CheckConstraint,
    Enum,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
    func,
    text,
)
from sqlalchemy.orm import Mapped, mapped_column, relationship

from backend.db.base import Base, utcnow
from backend.supervisors.tiers import Tier


class Role(StrEnum):
    """What a person may do; crowd and expert also name the tier their labels count for."""

    crowd = "crowd"
    expert = "expert"
    admin = "admin"


# The tier a person's labels count for, by role (admins label as experts when they label at all).
ROLE_TIER: dict[Role, Tier] = {Role.crowd: Tier.crowd, Role.expert: Tier.expert}


class RunStatus(StrEnum):
    pending = "pending"
    running = "running"
    waiting_for_labels = "waiting_for_labels"
    done = "done"
    failed = "failed"
    paused = "paused"
    cancelled = "cancelled"


class RolloutStatus(StrEnum):
    recorded = "recorded"
    labelled = "labelled"


class TaskStatus(StrEnum):
    open = "open"
    done = "done"


class AssignmentStatus(StrEnum):
    active = "active"
    submitted = "submitted"
    expired = "expired"


class JobStatus(StrEnum):
    queued = "queued"
    running = "running"
    done = "done"
    failed = "failed"
    dead = "dead"


# Seeds are unsigned 32-bit (backend.sim.seeds): a 64-bit column holds every one unchanged.
# SQLite's INTEGER is 64-bit already (and a BIGINT there would not be a rowid alias).
Seed = BigInteger().with_variant(Integer(), "sqlite")


def _in(column: str, values: type[StrEnum]) -> str:
    return f"{column} IN ({', '.join(repr(v.value) for v in values)})"


def _enum(values: type[StrEnum], length: int) -> Enum:
    """A column of an enum's values as VARCHAR(length); its CHECK, if any, is in __table_args__."""
    return Enum(
        values,
        native_enum=False,
        create_constraint=False,
        length=length,
        values_callable=lambda members: [m.value for m in members],
    )


class Person(Base):
    __tablename__ = "people"
    __table_args__ = (
        CheckConstraint(_in("role", Role), name="role"),
        # Names are unique without regard to case ("CROWD1" is "crowd1").
        Index("uq_people_username_lower", func.lower(text("username")), unique=True),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    username: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[Role] = mapped_column(_enum(Role, 16))
    password_hash: Mapped[str] = mapped_column(String(255))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    disabled: Mapped[bool] = mapped_column(Boolean, default=False, server_default=text("false"))
    # Tokens issued (iat, Unix seconds) before this are refused: set by a password change or
    # by disabling the account, read on every request, so it acts at once in every process.
    tokens_valid_after: Mapped[float] = mapped_column(Float, default=0.0, server_default=text("0"))


class RevokedToken(Base):
    """A signed-out token (by its sha256), refused until it would have expired anyway."""

    __tablename__ = "revoked_tokens"

    token_hash: Mapped[str] = mapped_column(String(64), primary_key=True)
    person_id: Mapped[int] = mapped_column(ForeignKey("people.id"))
    expires_at: Mapped[float] = mapped_column(Float)  # the token's exp (Unix seconds)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Run(Base):
    __tablename__ = "runs"
    __table_args__ = (CheckConstraint(_in("status", RunStatus), name="status"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    # [{"tier": str, "demos": int, "cost_per_demo": float | None}, ...] in hierarchy order
    tiers: Mapped[list[dict[str, Any]]] = mapped_column(JSON)
    strategy: Mapped[str] = mapped_column(String(32))
    epsilon: Mapped[float] = mapped_column(Float)
    rollouts_per_round: Mapped[int] = mapped_column(Integer)
    seed: Mapped[int] = mapped_column(Seed)
    max_rounds_per_tier: Mapped[int] = mapped_column(Integer)  # K
    beta: Mapped[float] = mapped_column(Float)
    budget: Mapped[float | None] = mapped_column(Float)
    options: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)  # training settings
    status: Mapped[RunStatus] = mapped_column(_enum(RunStatus, 24), default=RunStatus.pending)
    current_tier: Mapped[Tier | None] = mapped_column(_enum(Tier, 16))
    round: Mapped[int] = mapped_column(Integer, default=0)
    error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)

    def tier_settings(self, tier: str) -> dict[str, Any]:
        """This run's settings for one tier; ValueError if the tier is not in its hierarchy."""
        for entry in self.tiers:
            if entry["tier"] == tier:
                return entry
        raise ValueError(f"tier {str(tier)!r} is not in run {self.id}'s hierarchy")


class Rollout(Base):
    __tablename__ = "rollouts"
    __table_args__ = (
        CheckConstraint(_in("status", RolloutStatus), name="status"),
        Index("ix_rollouts_run_id_round", "run_id", "round"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"))
    round: Mapped[int] = mapped_column(Integer)
    tier: Mapped[Tier | None] = mapped_column(_enum(Tier, 16))  # the tier whose round it is
    policy_version: Mapped[int | None] = mapped_column(Integer)  # None: no policy yet
    seed: Mapped[int | None] = mapped_column(Seed)
    config: Mapped[dict[str, Any] | None] = mapped_column(JSON)  # SceneConfig.to_dict()
    outcome: Mapped[int | None] = mapped_column(Integer)  # 0/1/2 at the roll-out's end
    status: Mapped[RolloutStatus] = mapped_column(
        _enum(RolloutStatus, 16), default=RolloutStatus.recorded
    )
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    frames: Mapped[list[Frame]] = relationship(
        back_populates="rollout", order_by="Frame.t", lazy="raise_on_sql"
    )


class Frame(Base):
    __tablename__ = "frames"
    __table_args__ = (UniqueConstraint("rollout_id", "t"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    # None: a practice frame of the tutorial (known_answers), which belongs to no roll-out.
    rollout_id: Mapped[int | None] = mapped_column(ForeignKey("rollouts.id"))
    t: Mapped[int] = mapped_column(Integer)
    image_key: Mapped[str] = mapped_column(String(64))  # sha256 of the PNG, see frames.FrameStore
    state: Mapped[list[float]] = mapped_column(JSON)
    policy_control: Mapped[list[float]] = mapped_column(JSON)
    # Enough of the physics world for programmatic supervisors to label this frame later.
    world_snapshot: Mapped[dict[str, Any] | None] = mapped_column(JSON)

    rollout: Mapped[Rollout | None] = relationship(back_populates="frames", lazy="raise_on_sql")


class LabelTask(Base):
    """One roll-out waiting for one human tier's labels: the queue assignments are leased from.

    The lease lives on this row (lease_expires_at), so claiming it is one row lock and one update:
    on PostgreSQL `FOR UPDATE SKIP LOCKED` plus the re-checked WHERE never hands it out twice.
    """

    __tablename__ = "label_tasks"
    __table_args__ = (
        UniqueConstraint("rollout_id", "tier"),
        CheckConstraint(_in("status", TaskStatus), name="status"),
        Index("ix_label_tasks_tier_status", "tier", "status"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"))
    rollout_id: Mapped[int] = mapped_column(ForeignKey("rollouts.id"))
    tier: Mapped[Tier] = mapped_column(_enum(Tier, 16))
    status: Mapped[TaskStatus] = mapped_column(_enum(TaskStatus, 8), default=TaskStatus.open)
    lease_expires_at: Mapped[datetime | None] = mapped_column()
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    done_at: Mapped[datetime | None] = mapped_column()


class Assignment(Base):
    __tablename__ = "assignments"
    __table_args__ = (
        CheckConstraint(_in("status", AssignmentStatus), name="status"),
        # The hard guarantee behind the lease: at most one active assignment per task.
        Index(
            "uq_assignments_active_task",
            "task_id",
            unique=True,
            sqlite_where=text("status = 'active'"),
            postgresql_where=text("status = 'active'"),
        ),
        Index("ix_assignments_person_id", "person_id"),
    )

    id: Mapped[str] = mapped_column(String(36), primary_key=True)  # uuid4
    task_id: Mapped[int] = mapped_column(ForeignKey("label_tasks.id"))
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"))
    rollout_id: Mapped[int] = mapped_column(ForeignKey("rollouts.id"))
    tier: Mapped[Tier] = mapped_column(_enum(Tier, 16))
    person_id: Mapped[int] = mapped_column(ForeignKey("people.id"))
    status: Mapped[AssignmentStatus] = mapped_column(
        _enum(AssignmentStatus, 16), default=AssignmentStatus.active
    )
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[datetime] = mapped_column()
    submitted_at: Mapped[datetime | None] = mapped_column()
    submission_hash: Mapped[str | None] = mapped_column(String(64))  # idempotency of the submit
    labels_count: Mapped[int | None] = mapped_column(Integer)
    cost: Mapped[float | None] = mapped_column(Float)
    # The cost held back from a budgeted run's budget while the lease runs (None: no budget).
    reserved: Mapped[float | None] = mapped_column(Float)


class CostEntry(Base):
    """One charge. Append-only: no code path updates or deletes, and triggers refuse it."""

    __tablename__ = "cost_ledger"
    __table_args__ = (Index("ix_cost_ledger_run_id_tier", "run_id", "tier"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"))
    tier: Mapped[Tier] = mapped_column(_enum(Tier, 16))
    person_id: Mapped[int | None] = mapped_column(ForeignKey("people.id"))
    rollout_id: Mapped[int | None] = mapped_column(ForeignKey("rollouts.id"))
    assignment_id: Mapped[str | None] = mapped_column(ForeignKey("assignments.id"))
    labels: Mapped[int] = mapped_column(Integer)  # labels charged by this entry
    demos: Mapped[int] = mapped_column(Integer)  # demonstrations (full roll-outs) it completes
    amount: Mapped[float] = mapped_column(Float)
    reason: Mapped[str] = mapped_column(String(200))
    idempotency_key: Mapped[str] = mapped_column(String(200), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Label(Base):
    __tablename__ = "labels"
    __table_args__ = (
        UniqueConstraint("frame_id", "tier", "assignment_id"),
        Index("ix_labels_run_id_tier", "run_id", "tier"),
        Index("ix_labels_ledger_entry_id", "ledger_entry_id"),  # a charge's labels
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    frame_id: Mapped[int] = mapped_column(ForeignKey("frames.id"))
    rollout_id: Mapped[int] = mapped_column(ForeignKey("rollouts.id"))  # denormalised for export
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"))  # denormalised for export
    tier: Mapped[Tier] = mapped_column(_enum(Tier, 16))
    person_id: Mapped[int | None] = mapped_column(ForeignKey("people.id"))  # None: programmatic
    assignment_id: Mapped[str | None] = mapped_column(ForeignKey("assignments.id"))
    ledger_entry_id: Mapped[int] = mapped_column(ForeignKey("cost_ledger.id"))  # its charge
    control: Mapped[list[float]] = mapped_column(JSON)
    cost: Mapped[float] = mapped_column(Float)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class PolicyVersion(Base):
    __tablename__ = "policy_versions"
    __table_args__ = (UniqueConstraint("run_id", "version"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"))
    version: Mapped[int] = mapped_column(Integer)
    tier: Mapped[Tier] = mapped_column(_enum(Tier, 16))
    round: Mapped[int] = mapped_column(Integer)
    blob_key: Mapped[str] = mapped_column(String(64))  # sha256 of the state-dict file
    size_bytes: Mapped[int] = mapped_column(Integer)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Evaluation(Base):
    __tablename__ = "evaluations"
    __table_args__ = (UniqueConstraint("run_id", "policy_version"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"))
    policy_version_id: Mapped[int] = mapped_column(ForeignKey("policy_versions.id"))
    policy_version: Mapped[int] = mapped_column(Integer)
    tier: Mapped[Tier] = mapped_column(_enum(Tier, 16))
    round: Mapped[int] = mapped_column(Integer)
    cumulative_cost: Mapped[float] = mapped_column(Float)
    score: Mapped[float] = mapped_column(Float)  # mean outcome, 0..2
    outcomes: Mapped[list[int]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Job(Base):
    """A unit of the worker's work, claimed with a lease (see backend.db.jobs)."""

    __tablename__ = "jobs"
    __table_args__ = (
        CheckConstraint(_in("status", JobStatus), name="status"),
        Index("ix_jobs_status_run_after", "status", "run_after"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    kind: Mapped[str] = mapped_column(String(64))
    payload: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    run_id: Mapped[int | None] = mapped_column(ForeignKey("runs.id"))
    status: Mapped[JobStatus] = mapped_column(_enum(JobStatus, 16), default=JobStatus.queued)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=5)
    run_after: Mapped[datetime] = mapped_column(default=utcnow)
    lease_owner: Mapped[str | None] = mapped_column(String(200))
    lease_expires_at: Mapped[datetime | None] = mapped_column()
    last_error: Mapped[str | None] = mapped_column(Text)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    idempotency_key: Mapped[str | None] = mapped_column(String(200), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column()


# --- known answers (db/known_answers.py) ----------------------------------------------------------


class KnownAnswer(Base):
    """One frame with its simulated expert's answer: a practice frame (a frame of no roll-out,
    rollout_id None) or a quality frame (a frame of a real roll-out)."""

    __tablename__ = "known_answers"
    __table_args__ = (CheckConstraint("purpose IN ('practice', 'quality')", name="purpose"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    frame_id: Mapped[int] = mapped_column(ForeignKey("frames.id"), unique=True)
    expert_control: Mapped[list[float]] = mapped_column(JSON)
    source: Mapped[str] = mapped_column(String(32))  # the tier that answered: "sim_expert"
    scene_seed: Mapped[int] = mapped_column(Seed)  # a roll-out's: unsigned 32-bit
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    purpose: Mapped[str] = mapped_column(String(16), default="practice", server_default="practice")


class KnownAnswerResponse(Base):
    """One person's answer to a known-answer frame, in the tutorial or inside real work.

    Rows for real work are created when the frame is mixed into an assignment (control still
    None) and completed when the assignment is submitted, so only frames actually handed out
    with an assignment are accepted in its submission.
    """

    __tablename__ = "known_answer_responses"
    __table_args__ = (
        UniqueConstraint("assignment_id", "known_answer_id"),
        CheckConstraint("context IN ('tutorial', 'assignment')", name="context"),
        Index("ix_known_answer_responses_person_id", "person_id"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    known_answer_id: Mapped[int] = mapped_column(ForeignKey("known_answers.id"))
    person_id: Mapped[int] = mapped_column(ForeignKey("people.id"))
    assignment_id: Mapped[str | None] = mapped_column(ForeignKey("assignments.id"))
    context: Mapped[str] = mapped_column(String(16))
    position: Mapped[int | None] = mapped_column()  # where in the assignment's frames it sat
    control: Mapped[list[float] | None] = mapped_column(JSON)
    distance: Mapped[float | None] = mapped_column(Float)
    agrees: Mapped[bool | None] = mapped_column(Boolean)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    answered_at: Mapped[datetime | None] = mapped_column()


# --- online runs (db/online.py) -------------------------------------------------------------------


class RunLoop(Base):
    __tablename__ = "run_loops"

    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), primary_key=True)
    dagger_state: Mapped[dict[str, Any]] = mapped_column(JSON)
    dataset_key: Mapped[str | None] = mapped_column(String(64))  # sha256 of the .npz file
    plan: Mapped[dict[str, Any] | None] = mapped_column(JSON)  # RoundPlan.to_dict() in flight
    finished: Mapped[bool] = mapped_column(Boolean, default=False)  # no more rounds to plan
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)


class OnlineRollout(Base):
    __tablename__ = "online_rollouts"
    __table_args__ = (UniqueConstraint("run_id", "plan_index"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"))
    global_round: Mapped[int] = mapped_column(Integer)
    plan_index: Mapped[int] = mapped_column(Integer)  # RolloutSpec.rollout_id
    rollout_id: Mapped[int] = mapped_column(ForeignKey("rollouts.id"), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class FrameRoute(Base):
    """What a per-state run's worker decided for one frame (backend/db/frame_routes.py): which
    tier labels it (None: the gate left it unlabelled), where the router sent it, whether every
    tier labels it (an audit or an overlap roll-out), and the signals the decision rested on."""

    __tablename__ = "frame_routes"
    __table_args__ = (Index("ix_frame_routes_run_id", "run_id"),)

    frame_id: Mapped[int] = mapped_column(ForeignKey("frames.id"), primary_key=True)
    rollout_id: Mapped[int] = mapped_column(ForeignKey("rollouts.id"), index=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"))
    chosen: Mapped[Tier | None] = mapped_column(_enum(Tier, 16))
    routed: Mapped[Tier | None] = mapped_column(_enum(Tier, 16))
    audited: Mapped[bool] = mapped_column(Boolean)
    confidence: Mapped[float] = mapped_column(Float)
    spread: Mapped[float | None] = mapped_column(Float)  # the ensemble's, where gated by novelty
    risk: Mapped[float | None] = mapped_column(Float)  # P(outcome 0), where the risk model asked
    p_differ: Mapped[list[float] | None] = mapped_column(JSON)  # per pair, where a model asked
    said_differ: Mapped[list[bool] | None] = mapped_column(JSON)  # per pair: p >= its threshold

    def sent_to(self, tier: str) -> bool:
        """Whether the tier labels this frame (frame_routes.SENT_TO_TIER, in SQL)."""
        return self.audited or self.chosen == tier


# --- label reviews (db/reviews.py) ----------------------------------------------------------------


class LabelReview(Base):
    __tablename__ = "label_reviews"
    __table_args__ = (CheckConstraint("decision IN ('approved', 'rejected')", name="decision"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    label_id: Mapped[int] = mapped_column(ForeignKey("labels.id"), unique=True)
    decision: Mapped[str] = mapped_column(String(16))
    reviewer_id: Mapped[int] = mapped_column(ForeignKey("people.id"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)


# --- login throttling (db/throttle.py) ------------------------------------------------------------


class LoginFailures(Base):
    __tablename__ = "login_failures"

    throttle_key: Mapped[str] = mapped_column(String(200), primary_key=True)  # ip:… or name:…
    failures: Mapped[int] = mapped_column(Integer)
    window_started: Mapped[float] = mapped_column(Float)
    locked_until: Mapped[float] = mapped_column(Float)


# --- frames a person could not judge (db/unsure.py) -----------------------------------------------


class UnsureFrame(Base):
    __tablename__ = "unsure_frames"
    __table_args__ = (Index("ix_unsure_frames_person_id", "person_id"),)

    assignment_id: Mapped[str] = mapped_column(ForeignKey("assignments.id"), primary_key=True)
    frame_id: Mapped[int] = mapped_column(ForeignKey("frames.id"), primary_key=True)
    person_id: Mapped[int] = mapped_column(ForeignKey("people.id"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


# --- crowd marketplaces (db/marketplaces.py) ------------------------------------------------------


class MarketplaceWorker(Base):
    """A crowd person who is a marketplace's worker: one account per (marketplace, id)."""

    __tablename__ = "marketplace_workers"
    __table_args__ = (
        UniqueConstraint("marketplace", "worker_id"),
        CheckConstraint("marketplace IN ('mturk', 'prolific')", name="marketplace"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    marketplace: Mapped[str] = mapped_column(String(16))
    worker_id: Mapped[str] = mapped_column(String(64))  # MTurk's WorkerId, Prolific's PID
    person_id: Mapped[int] = mapped_column(ForeignKey("people.id"), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class MarketplaceSession(Base):
    """One MTurk assignment (or Prolific session) of one worker for one run, and the Ladder
    assignment it labels (None until the page leases one)."""

    __tablename__ = "marketplace_sessions"
    __table_args__ = (
        UniqueConstraint("marketplace", "external_id", "person_id"),
        CheckConstraint("marketplace IN ('mturk', 'prolific')", name="marketplace"),
        Index("ix_marketplace_sessions_run_id", "run_id"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    marketplace: Mapped[str] = mapped_column(String(16))
    external_id: Mapped[str] = mapped_column(String(64))  # assignmentId / SESSION_ID
    study_id: Mapped[str] = mapped_column(String(64))  # hitId / STUDY_ID
    person_id: Mapped[int] = mapped_column(ForeignKey("people.id"))
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"))
    assignment_id: Mapped[str | None] = mapped_column(ForeignKey("assignments.id"), unique=True)
    submit_to: Mapped[str | None] = mapped_column(String(200))  # MTurk's turkSubmitTo origin
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    completed_at: Mapped[datetime | None] = mapped_column()


class MarketplaceRunSettings(Base):
    """A run's own marketplace settings (else the process's: Settings.prolific_completion_code)."""

    __tablename__ = "marketplace_run_settings"

    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), primary_key=True)
    prolific_completion_code: Mapped[str | None] = mapped_column(String(64))
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)
