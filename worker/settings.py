"""The worker's settings, from the environment (LADDER_WORKER_*), next to backend.settings'."""

from __future__ import annotations

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class WorkerSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="LADDER_WORKER_", extra="ignore")

    lease_seconds: float = Field(default=60.0, gt=0, description="a claimed job's lease")
    heartbeat_seconds: float | None = Field(
        default=None, gt=0, description="lease renewal interval; default a third of the lease"
    )
    poll_seconds: float = Field(default=0.5, gt=0, description="sleep when there is no job")
    sweep_seconds: float = Field(
        default=1.0, gt=0, description="how often to look for new runs and completed rounds"
    )
    max_attempts: int = Field(default=5, ge=1, description="claims of one job before it is dead")
    retry_base_seconds: float = Field(default=2.0, ge=0, description="first retry's delay")
    retry_max_seconds: float = Field(default=300.0, ge=0, description="longest retry delay")
    grace_seconds: float = Field(
        default=30.0,
        ge=0,
        description="after SIGTERM, how long the job in hand may run before it is released",
    )
    # One: the worker shares its cores with the server, the labelling bots and other workers, and
    # torch's threads collapse when a core is taken (the default network's training on 2 shared
    # cores: 541 samples/s on one thread, 112 on two; benchmarks/train.py). Scale out with
    # processes (`ladder worker --concurrency N`) instead.
    torch_threads: int = Field(default=1, ge=1, description="torch's intra-op threads per process")
    # A worker started while the database restarts (or before it is up) waits for it, as a
    # running worker rides out an outage, instead of exiting (benchmarks/faults.py, drill 3).
    database_wait_seconds: float = Field(
        default=120.0, ge=0, description="at start, how long to wait for an unreachable database"
    )
    # Fault injection for tests and drills: "kind=seconds,..." holds each job of that kind for so
    # long after its work is computed and before its result is committed (where a crash hurts most).
    hold: str = Field(default="", description="kind=seconds,... (fault-injection drills)")

    @field_validator("hold")
    @classmethod
    def _parse_check(cls, value: str) -> str:
        parse_hold(value)
        return value

    @property
    def heartbeat_interval(self) -> float:
        return self.heartbeat_seconds or self.lease_seconds / 3.0

    @property
    def holds(self) -> dict[str, float]:
        return parse_hold(self.hold)

    def retry_delay(self, attempts: int) -> float:
        """Exponential backoff: base, 2 base, 4 base, ... capped at retry_max_seconds."""
        return min(self.retry_base_seconds * 2 ** max(attempts - 1, 0), self.retry_max_seconds)


def parse_hold(spec: str) -> dict[str, float]:
    """'train=5,rollout=2.5' -> {'train': 5.0, 'rollout': 2.5}; ValueError naming a bad item."""
    holds: dict[str, float] = {}
    for item in (part.strip() for part in spec.split(",")):
        if not item:
            continue
        kind, sep, seconds = item.partition("=")
        try:
            value = float(seconds)
        except ValueError:
            value = -1.0
        if not sep or not kind or not value >= 0:
            raise ValueError(f"bad hold {item!r}: expected kind=seconds with seconds >= 0")
        holds[kind.strip()] = value
    return holds
