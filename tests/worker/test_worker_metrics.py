"""A `ladder worker` process's metrics, as Prometheus sees them: the worker counts into the data
folder's metric files, and the server's /metrics (another process) adds them up. Its JSON logs
parse line by line."""

from __future__ import annotations

import json

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families
from sqlalchemy import func, select
from test_signals import run_to_the_end, start_worker

from backend.db.jobs import enqueue_job
from backend.db.models import Label
from backend.db.runs import get_run
from backend.health import free_port, server_env, start_server

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"], indirect=True)]


def scrape_through_a_server(settings) -> dict[tuple[str, frozenset], float]:
    port = free_port()
    server = start_server(server_env(settings), port)
    try:
        text = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=10).text
    finally:
        server.terminate()
        server.wait(timeout=30)
    return {
        (s.name, frozenset(s.labels.items())): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def test_a_worker_process_counts_jobs_durations_labels_and_failures(
    db, settings, make_run, tmp_path
):
    run_id = make_run()
    with db.session() as session:  # a job that cannot run: it fails once and is dead
        enqueue_job(session, "label", {}, max_attempts=1)
    worker = start_worker(settings, tmp_path, "--idle-exit", "3", LADDER_LOG_FORMAT="json")
    run_to_the_end(db, run_id, worker, timeout=300)
    log = (tmp_path / "worker.log").read_text()
    with db.session(write=False) as session:
        assert get_run(session, run_id).status == "done", log[-3000:]
        labels = session.scalar(
            select(func.count()).select_from(Label).where(Label.tier == "analytical")
        )
    assert any(settings.data_dir.joinpath("metrics").glob("counter_*.db"))

    samples = scrape_through_a_server(settings)

    def value(name: str, **labels: str) -> float:
        return samples.get((name, frozenset(labels.items())), 0.0)

    assert labels > 0 and value("ladder_labels_total", tier="analytical") == labels
    assert value("ladder_jobs_finished_total", kind="start_run", result="done") == 1
    assert value("ladder_jobs_finished_total", kind="train", result="done") >= 1
    rollouts = value("ladder_job_duration_seconds_count", kind="rollout", result="done")
    assert rollouts >= 2
    assert value("ladder_job_duration_seconds_sum", kind="train", result="done") > 0
    assert value("ladder_job_failures_total", kind="label") == 1
    assert value("ladder_jobs_finished_total", kind="label", result="dead") == 1
    assert value("ladder_jobs", kind="label", status="dead") == 1
    assert value("ladder_runs", status="done") == 1

    # LADDER_LOG_FORMAT=json: every line the worker wrote is one JSON object.
    entries = [json.loads(line) for line in log.splitlines() if line.strip()]
    assert entries and all(e["process"] == "worker" for e in entries)
    assert any(e["level"] == "error" and "failed" in e["message"] for e in entries)
