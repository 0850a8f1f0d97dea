"""Process settings, from the environment (pydantic-settings): one `Settings` object per process.

Environment variables: LADDER_DATA_DIR, DATABASE_URL (or LADDER_DATABASE_URL), LADDER_SECRET_KEY and
the other LADDER_* names of the fields below. Without a secret, one is generated once into
<data dir>/secret_key (mode 0600) so tokens survive restarts.
"""

from __future__ import annotations

import os
import secrets
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import AliasChoices, Field, PrivateAttr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="LADDER_", extra="ignore")

    data_dir: Path = Field(default=Path("./data"), description="frames, policies, the SQLite file")
    database_url: str | None = Field(
        default=None,
        validation_alias=AliasChoices("DATABASE_URL", "LADDER_DATABASE_URL"),
        description="SQLAlchemy URL; default sqlite:///<data_dir>/ladder.db",
    )
    secret_key: str | None = Field(default=None, description="HS256 key for tokens and CSRF")

    access_token_minutes: float = Field(default=60.0, gt=0, description="bearer/cookie lifetime")
    max_body_bytes: int = Field(default=1_048_576, gt=0, description="larger bodies get 413")
    assignment_lease_seconds: float = Field(default=1800.0, gt=0)
    # On: crowd and expert people are handed real work only once they have answered every
    # practice frame of the tutorial (POST /assignments answers 403 until then).
    require_tutorial: bool = Field(default=False, description="tutorial before real work")

    # Failed logins, counted in the database (every server process shares the count): after
    # `login_max_failures` failures of one username from one client IP, or
    # `login_ip_max_failures` from one IP whatever the names, within `login_window_seconds`,
    # that pair or IP is refused with 429 for `login_lockout_seconds`.
    login_max_failures: int = Field(default=5, ge=1)
    login_ip_max_failures: int = Field(default=20, ge=1)
    login_window_seconds: float = Field(default=300.0, gt=0)
    login_lockout_seconds: float = Field(default=60.0, gt=0)
    # Password hashing is the costly part of a sign-in: at most this many at once per process
    # (the rest wait, without holding a request thread), and no more than
    # `login_max_waiting` waiting; beyond that a sign-in is answered 503 at once.
    login_hash_concurrency: int = Field(
        default_factory=lambda: max(1, (os.cpu_count() or 2) // 2), ge=1, le=256
    )
    login_max_waiting: int = Field(default=16, ge=0)
    # Proxies whose X-Forwarded-For / X-Forwarded-Proto are believed (uvicorn's
    # forwarded_allow_ips: comma-separated IPs or networks, "*" for any). Empty: none, so the
    # client IP the login throttle counts is the connection's own.
    trusted_proxies: str = Field(default="", description="e.g. 127.0.0.1,10.0.0.0/8")

    # argon2id cost (RFC 9106 second recommended profile by default); tests may lower it.
    argon2_time_cost: int = Field(default=3, ge=1)
    argon2_memory_kib: int = Field(default=65536, ge=8)
    argon2_parallelism: int = Field(default=4, ge=1)

    sqlite_busy_timeout_ms: int = Field(default=5000, ge=0)
    server_threads: int = Field(default=40, ge=1, le=1000, description="request thread pool")
    storage_min_free_bytes: int = Field(
        default=16 * 1024 * 1024,
        ge=0,
        description="/health reports storage full below this much free space in the data folder",
    )
    cookie_secure: bool = Field(
        default=False, description="set the Secure flag on the session cookie"
    )

    # Operations (backend/metrics.py, backend/logs.py). /metrics answers loopback clients only,
    # unless a token is set: then anyone who sends `Authorization: Bearer <token>`, and no one
    # without it (a reverse proxy on the same host would make every client look local).
    metrics_token: str | None = Field(default=None, description="bearer token for /metrics")
    metrics_dir: Path | None = Field(
        default=None,
        description="the processes' shared metric files; default PROMETHEUS_MULTIPROC_DIR, "
        "else <data_dir>/metrics",
    )
    log_format: Literal["text", "json"] = Field(
        default="text", description="json: one JSON object a line (ladder serve, ladder worker)"
    )

    # The admin dashboard draws this results.json of `ladder experiment paper` (offline,
    # simulated supervisors) beside each live run's score-vs-cost plot (backend/api/reference.py).
    reference_results: Path | None = Field(
        default=None,
        description="results.json of ladder experiment paper shown beside live runs, e.g. "
        "experiments/results/quick/results.json",
    )

    # Crowd marketplaces (backend/db/marketplaces.py, docs/marketplaces.md). The page's public
    # https address, for the ExternalQuestion and the Prolific study URL (ladder marketplace);
    # origins besides MTurk's own that turkSubmitTo may name (a local stand-in of MTurk, for
    # tests and rehearsals: comma-separated, e.g. http://127.0.0.1:9000); the Prolific completion
    # code of runs that set none of their own; money per cost unit in the payment files.
    public_url: str | None = Field(default=None, description="e.g. https://ladder.example.org")
    mturk_submit_origins: str = Field(
        default="", description="extra turkSubmitTo origins allowed (a local stand-in of MTurk)"
    )
    prolific_completion_code: str | None = Field(
        default=None, pattern=r"^[A-Za-z0-9_-]{1,64}$", description="the default completion code"
    )
    marketplace_pay_rate: float = Field(
        default=1.0, ge=0, le=1e6, allow_inf_nan=False, description="money per cost unit"
    )

    _secret: str | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _argon2_memory_fits(self) -> Settings:
        if self.argon2_memory_kib < 8 * self.argon2_parallelism:
            raise ValueError("argon2_memory_kib must be at least 8 x argon2_parallelism")
        return self

    @field_validator("data_dir")
    @classmethod
    def _absolute(cls, value: Path) -> Path:
        return value.expanduser().resolve()

    @property
    def sqlalchemy_url(self) -> str:
        """The database URL in use (the SQLite default lives in the data folder)."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{self.data_dir / 'ladder.db'}"

    @property
    def extra_submit_origins(self) -> tuple[str, ...]:
        """The origins of mturk_submit_origins, lower-case, without a trailing slash."""
        return tuple(
            o.strip().rstrip("/").lower() for o in self.mturk_submit_origins.split(",") if o.strip()
        )

    @property
    def metrics_folder(self) -> Path:
        """Where every process of this deployment writes its metric files."""
        from backend.metrics import metrics_dir

        return metrics_dir(self.data_dir, self.metrics_dir)

    @property
    def frames_dir(self) -> Path:
        return self.data_dir / "frames"

    @property
    def policies_dir(self) -> Path:
        return self.data_dir / "policies"

    def ensure_data_dir(self) -> Path:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        return self.data_dir

    @property
    def secret(self) -> str:
        """LADDER_SECRET_KEY, else the key in <data dir>/secret_key, created on first use."""
        if self.secret_key:
            return self.secret_key
        if self._secret is None:
            path = self.ensure_data_dir() / "secret_key"
            if not path.exists():
                # Write a private temp file, then hard-link it into place: the link fails if
                # another process won the race, and nobody ever reads a half-written key.
                tmp = path.with_name(f".secret_key.{os.getpid()}.{secrets.token_hex(4)}")
                fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
                with os.fdopen(fd, "w") as f:
                    f.write(secrets.token_urlsafe(48))
                try:
                    os.link(tmp, path)
                except FileExistsError:
                    pass
                finally:
                    tmp.unlink()
            key = path.read_text().strip()
            if len(key) < 32:
                raise ValueError(f"{path} holds a secret shorter than 32 characters")
            self._secret = key
        return self._secret


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings, read from the environment once."""
    return Settings()
