"""Prometheus metrics of the server and the workers (prometheus-client, multiprocess mode).

Every process of a deployment (`ladder serve`, each `ladder worker`) counts into its own files in
one shared folder (PROMETHEUS_MULTIPROC_DIR, else LADDER_METRICS_DIR, else <data dir>/metrics:
workers already share the data folder for frames and policies), and the server's `/metrics`
adds them up (backend/api/routers/metrics.py). So one scrape of the API sees the workers too.

Counters and histograms live here; what the database already knows (queue depth, open and
expired leases, runs by status) is read from it at scrape time (`DatabaseCollector`), so it is
never a gauge that drifts or that a dead process leaves behind.

A full metrics folder (it is in the data folder by default) costs counts, never the process: the
files' blocks are allocated before they are mapped (`_AllocatedMmapedDict`), so running out of
space is an OSError, and each recording function below drops the count with a warning.

Every metric has labels: a child is created at its first `.labels()`, after `enable()` has
switched prometheus-client to the shared files, never at import time.
"""

from __future__ import annotations

import fcntl
import functools
import logging
import os
import re
import socket
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram, values
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.mmap_dict import _INITIAL_MMAP_SIZE, MmapedDict
from prometheus_client.multiprocess import MultiProcessCollector
from prometheus_client.registry import Collector

from backend.db.jobs import JobKind, live_job_counts
from backend.db.models import AssignmentStatus, JobStatus

log = logging.getLogger("ladder.metrics")

# Metrics of this process when multiprocess mode is off (in-process tests, a library user).
REGISTRY = CollectorRegistry(auto_describe=True)

LABELS = Counter(
    "ladder_labels",
    "Labels stored, per tier (people's through the API, programmatic tiers' by the worker)",
    ["tier"],
    registry=REGISTRY,
)
SUBMISSIONS = Counter(
    "ladder_submissions",
    "Label submissions accepted, per tier; result stored (new) or repeated (same body again)",
    ["tier", "result"],
    registry=REGISTRY,
)
RELEASES = Counter(
    "ladder_assignment_releases",
    "Assignments given back by their labeller (the roll-out went back to the queue), per tier",
    ["tier"],
    registry=REGISTRY,
)
LOGIN_FAILURES = Counter(
    "ladder_login_failures",
    "Failed sign-ins (API and pages), by reason: wrong_credentials (name or password)",
    ["reason"],
    registry=REGISTRY,
)
LOGIN_THROTTLED = Counter(
    "ladder_login_throttled",
    "Sign-ins refused by the throttle: locked (429, too many failures) or busy (503, hashing full)",
    ["reason"],
    registry=REGISTRY,
)
JOBS_FINISHED = Counter(
    "ladder_jobs_finished",
    "Job attempts ended, per kind; result done, failed (retried later), dead, deferred, lease_lost",
    ["kind", "result"],
    registry=REGISTRY,
)
JOB_FAILURES = Counter(
    "ladder_job_failures",
    "Failed job attempts (an exception in the handler), per kind",
    ["kind"],
    registry=REGISTRY,
)
# Jobs run from milliseconds (a skipped label job) to an hour (training the paper's network).
_JOB_BUCKETS = (0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300, 600, 1800, 3600)
JOB_SECONDS = Histogram(
    "ladder_job_duration_seconds",
    "Wall time of a job's attempt, per kind (train: a round's training; rollout: one roll-out)",
    ["kind", "result"],
    buckets=_JOB_BUCKETS,
    registry=REGISTRY,
)
HTTP_REQUESTS = Counter(
    "ladder_http_requests",
    "HTTP requests answered, per method, route template and status code",
    ["method", "route", "status"],
    registry=REGISTRY,
)
_HTTP_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10)
HTTP_SECONDS = Histogram(
    "ladder_http_request_duration_seconds",
    "Time to answer an HTTP request, per method and route template",
    ["method", "route"],
    buckets=_HTTP_BUCKETS,
    registry=REGISTRY,
)

_enabled_dir: Path | None = None


def metrics_dir(data_dir: Path, configured: Path | None = None) -> Path:
    """Where the processes' metric files go: PROMETHEUS_MULTIPROC_DIR when set (the library's own
    setting), else `configured` (LADDER_METRICS_DIR), else <data dir>/metrics."""
    env = os.environ.get("PROMETHEUS_MULTIPROC_DIR")
    if env:
        return Path(env)
    return configured if configured is not None else data_dir / "metrics"


def _host_tag() -> str:
    # Containers of one compose stack share the folder and all have small pids (often 1): the
    # host name (the container id) keeps their files apart. '_' separates the file name's
    # fields, so it is kept out.
    return re.sub(r"[^A-Za-z0-9.-]", "-", socket.gethostname())[:64] or "host"


def enable(directory: Path) -> Path:
    """Count into `directory` from now on (shared by every process of the deployment).

    Call once at process start, before any metric is touched. Children of this process inherit
    PROMETHEUS_MULTIPROC_DIR, so `ladder worker --concurrency N`'s processes count there too.
    """
    global _enabled_dir
    directory = Path(directory).expanduser().resolve()
    try:
        directory.mkdir(parents=True, exist_ok=True)
        if not os.access(directory, os.W_OK | os.X_OK):
            raise PermissionError("not writable")
    except OSError as exc:  # one line from the CLI, not a traceback from the first count
        raise ValueError(
            f"cannot write metrics into {directory} ({exc}); set LADDER_METRICS_DIR "
            "(or PROMETHEUS_MULTIPROC_DIR) to a writable folder every process shares"
        ) from None
    os.environ["PROMETHEUS_MULTIPROC_DIR"] = str(directory)
    host = _host_tag()
    ident = {"pid": -1, "name": ""}

    def process_identifier() -> str:
        # Asked at every increment (it notices a fork): a cached string, not a new one.
        pid = os.getpid()
        if pid != ident["pid"]:
            ident["pid"], ident["name"] = pid, f"{host}-{pid}"
        return ident["name"]

    values.MmapedDict = _AllocatedMmapedDict  # what MultiProcessValue opens its files with
    values.ValueClass = values.MultiProcessValue(process_identifier=process_identifier)
    _enabled_dir = directory
    return directory


class _AllocatedMmapedDict(MmapedDict):
    """prometheus-client's metric file, with its blocks allocated before they are mapped.

    The library sizes the file with truncate(), which leaves a hole; on a full file system the
    first write to a page of the hole through the mapping kills the process with SIGBUS (a full
    data folder stopped the worker, and the server, without a word). posix_fallocate raises
    OSError (ENOSPC) instead, before anything is mapped, and `_recording` drops that count.
    """

    def __init__(self, filename: str, read_mode: bool = False):
        if not read_mode:
            with open(filename, "a+b") as f:
                size = os.fstat(f.fileno()).st_size or _INITIAL_MMAP_SIZE
                os.posix_fallocate(f.fileno(), 0, size)
        super().__init__(filename, read_mode)

    def _init_value(self, key: str) -> None:
        # The library's entry: a 4-byte length, the key padded to 8 bytes, two doubles; it
        # doubles the file until the entry fits.
        length = len(key.encode("utf-8"))
        needed = self._used + 4 + length + (8 - (length + 4) % 8) + 16
        capacity = self._capacity
        while needed > capacity:
            capacity *= 2
        if capacity > self._capacity:
            os.posix_fallocate(self._f.fileno(), 0, capacity)
        super()._init_value(key)


_DROPPED_WARNING_EVERY_S = 60.0
_last_dropped_warning = [float("-inf")]


def _recording(record: Callable[..., None]) -> Callable[..., None]:
    """A count that cannot be written (the metrics folder is full: OSError) is dropped, with a
    warning at most once a minute; the request or the job goes on."""

    @functools.wraps(record)
    def recorded(*args: Any, **kwargs: Any) -> None:
        try:
            record(*args, **kwargs)
        except OSError as exc:
            now = time.monotonic()
            if now - _last_dropped_warning[0] >= _DROPPED_WARNING_EVERY_S:
                _last_dropped_warning[0] = now
                log.warning("metrics not recorded (%s: %s): %s", record.__name__, exc, _enabled_dir)

    return recorded


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def compact_dead_processes(directory: Path) -> int:
    """Fold the metric files of this host's finished processes into one archive file per type;
    returns how many files it folded.

    Every process start adds its own files (the pid names them), so a folder that sees many
    restarts would grow, and every scrape reads it all. The totals stay the same (a counter that
    went down would read as a reset). Called by `ladder serve` before it listens, so none of its
    scrapes sees the folder half-compacted; a lock keeps two starts from folding the same files.
    """
    directory = Path(directory)
    if not directory.is_dir():
        return 0
    host = _host_tag()
    pattern = re.compile(rf"(counter|histogram|summary)_{re.escape(host)}-(\d+)\.db")
    with open(directory / ".compact.lock", "a") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return 0
        dead: dict[str, list[Path]] = {}
        for path in directory.iterdir():
            match = pattern.fullmatch(path.name)
            if match and int(match.group(2)) != os.getpid() and not _alive(int(match.group(2))):
                dead.setdefault(match.group(1), []).append(path)
        for typ, paths in dead.items():
            archive = directory / f"{typ}_{host}-archive.db"
            totals: dict[str, float] = {}
            for source in ([archive] if archive.exists() else []) + paths:
                for key, value, _timestamp, _pos in MmapedDict.read_all_values_from_file(
                    str(source)
                ):
                    totals[key] = totals.get(key, 0.0) + value
            # Written aside and renamed into place: a reader sees the old archive or the new.
            tmp = directory / f".{typ}_{host}-archive.tmp"
            tmp.unlink(missing_ok=True)
            out = MmapedDict(str(tmp))
            for key, value in totals.items():
                out.write_value(key, value, 0.0)
            out.close()
            os.replace(tmp, archive)
            for path in paths:
                path.unlink(missing_ok=True)
        return sum(len(paths) for paths in dead.values())


def enabled_dir() -> Path | None:
    """The shared folder this process counts into, or None (in-process counters only)."""
    return _enabled_dir


def registry_for_scrape(extra: Collector | None = None) -> CollectorRegistry:
    """A registry holding every process's metrics (or this process's alone), plus `extra`."""
    if _enabled_dir is not None:
        registry = CollectorRegistry()
        MultiProcessCollector(registry, path=str(_enabled_dir))
    else:
        registry = CollectorRegistry()
        registry.register(_Forward(REGISTRY))
    if extra is not None:
        registry.register(extra)
    return registry


class _Forward(Collector):
    """Collects another registry's metrics (the in-process ones) into a scrape's registry."""

    def __init__(self, source: CollectorRegistry):
        self.source = source

    def collect(self) -> Iterator[Metric]:
        yield from self.source.collect()


# -- what the code calls (one line at each place it counts) ---------------------------------


@_recording
def labels_stored(tier: str, count: int) -> None:
    if count > 0:
        LABELS.labels(tier).inc(count)


@_recording
def submission(tier: str, created: bool, labels: int) -> None:
    """An accepted label submission (a repeat of the same body stores nothing new)."""
    SUBMISSIONS.labels(tier, "stored" if created else "repeated").inc()
    if created:
        labels_stored(tier, labels)


@_recording
def lease_released(tier: str) -> None:
    RELEASES.labels(tier).inc()


@_recording
def login_failed(reason: str = "wrong_credentials") -> None:
    LOGIN_FAILURES.labels(reason).inc()


@_recording
def login_throttled(reason: str) -> None:
    LOGIN_THROTTLED.labels(reason).inc()


@_recording
def job_finished(
    kind: str,
    result: str,
    seconds: float,
    payload: Mapping[str, Any] | None = None,
    outcome: Mapping[str, Any] | None = None,
) -> None:
    """A job attempt ended (result: done, failed, dead, deferred, lease_lost); a programmatic
    tier's label job also counts its labels."""
    JOBS_FINISHED.labels(kind, result).inc()
    JOB_SECONDS.labels(kind, result).observe(seconds)
    if result in (JobStatus.failed, JobStatus.dead):
        JOB_FAILURES.labels(kind).inc()
    if kind == JobKind.label and result == JobStatus.done and payload and outcome:
        labels = outcome.get("labels")
        if isinstance(labels, int):
            labels_stored(str(payload.get("tier", "unknown")), labels)


_http_children: dict[tuple[str, str, int], tuple[Any, Any]] = {}


@_recording
def http_request(method: str, route: str, status: int, seconds: float) -> None:
    # Every request passes here: the labelled children are looked up once per series.
    key = (method, route, status)
    children = _http_children.get(key)
    if children is None:
        children = (
            HTTP_REQUESTS.labels(method, route, str(status)),
            HTTP_SECONDS.labels(method, route),
        )
        _http_children[key] = children
    children[0].inc()
    children[1].observe(seconds)


# -- read from the database at scrape time ---------------------------------------------------


class DatabaseCollector(Collector):
    """Queue depth, leases and runs, counted in the database when Prometheus scrapes.

    Lease events are totals over the assignments table: every row was a lease handed out, and
    its status says how it ended (an active lease past its time counts as expired: claims treat
    it so). A released assignment is stored as expired, so `expired` counts those too, and
    ladder_assignment_releases_total tells them apart; a status added later shows up under its
    own name.
    """

    def __init__(self, db: Any):
        self.db = db

    def collect(self) -> Iterator[Metric]:
        up = GaugeMetricFamily("ladder_metrics_database_up", "1 when the scrape read the database")
        try:
            jobs, leases, runs = self._read()
        except Exception:  # a scrape must answer even while the database is away
            log.warning("metrics: reading the database failed", exc_info=True)
            up.add_metric([], 0)
            yield up
            return
        up.add_metric([], 1)
        yield up

        queue = GaugeMetricFamily(
            "ladder_jobs",
            "Jobs not done, by kind and status (queued: new or to retry, running, failed, dead)",
            labels=["kind", "status"],
        )
        for (kind, status), count in sorted(jobs.items()):
            queue.add_metric([kind, status], count)
        yield queue

        events = CounterMetricFamily(
            "ladder_assignment_leases",
            "Assignment leases by tier: handed_out, and how they ended (submitted; expired: "
            "ran out or released)",
            labels=["tier", "event"],
        )
        open_ = GaugeMetricFamily(
            "ladder_assignment_leases_open", "Leases held now (active, in time)", labels=["tier"]
        )
        for tier, by_status in sorted(leases.items()):
            events.add_metric([tier, "handed_out"], sum(by_status.values()))
            for status, count in sorted(by_status.items()):
                if status != AssignmentStatus.active:
                    events.add_metric([tier, status], count)
            open_.add_metric([tier], by_status.get(AssignmentStatus.active, 0))
        yield events
        yield open_

        by_run = GaugeMetricFamily("ladder_runs", "Runs by status", labels=["status"])
        for status, count in sorted(runs.items()):
            by_run.add_metric([status], count)
        yield by_run

    def _read(self) -> tuple[dict, dict, dict]:
        from sqlalchemy import and_, case, func, select

        from backend.db.base import utcnow
        from backend.db.models import Assignment, Run

        now = utcnow()
        with self.db.session(write=False) as session:
            # Done jobs are history (ladder_jobs_finished_total counts them).
            jobs = live_job_counts(session)
            status = case(
                (
                    and_(
                        Assignment.status == AssignmentStatus.active, Assignment.expires_at <= now
                    ),
                    AssignmentStatus.expired.value,
                ),
                else_=Assignment.status,
            )
            leases: dict[str, dict[str, int]] = {}
            for tier, state, count in session.execute(
                select(Assignment.tier, status, func.count()).group_by(Assignment.tier, status)
            ):
                by_status = leases.setdefault(tier, {})
                by_status[state] = by_status.get(state, 0) + count
            runs = {
                status: count
                for status, count in session.execute(
                    select(Run.status, func.count()).group_by(Run.status)
                )
            }
        return jobs, leases, runs
