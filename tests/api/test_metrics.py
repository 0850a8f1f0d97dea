"""/metrics as Prometheus sees it: `ladder serve` in its own process, labelled through over HTTP,
scraped over HTTP, on SQLite and PostgreSQL; who may read it; JSON logs."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import httpx
import pytest
from api_support import PASSWORD, REPO, labels_body, start_server
from database_support import cheap_settings
from prometheus_client.parser import text_string_to_metric_families

from backend.db.jobs import enqueue_job

Samples = dict[tuple[str, frozenset], float]


def scrape(url: str, headers: dict[str, str] | None = None) -> Samples:
    r = httpx.get(f"{url}/metrics", headers=headers, timeout=10)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/plain")
    return {
        (s.name, frozenset(s.labels.items())): s.value
        for family in text_string_to_metric_families(r.text)
        for s in family.samples
    }


def value(samples: Samples, name: str, **labels: str) -> float:
    return samples.get((name, frozenset(labels.items())), 0.0)


def sign_in(url: str, username: str, password: str = PASSWORD) -> httpx.Response:
    return httpx.post(
        f"{url}/api/v1/auth/token", data={"username": username, "password": password}, timeout=30
    )


def bearer(url: str, username: str) -> dict[str, str]:
    r = sign_in(url, username)
    assert r.status_code == 200, r.text
    return {"Authorization": f"Bearer {r.json()['access_token']}"}


def test_labelling_through_the_api_moves_the_counters(world, server_factory):
    server = server_factory(world.settings)
    url = server.url
    world.user("crowd", "carol")
    run_id = world.run()
    world.rollout(run_id, "crowd")
    with world.db.session() as session:
        enqueue_job(session, "train", {"round": 1}, run_id=run_id)
    before = scrape(url)
    assert value(before, "ladder_labels_total", tier="crowd") == 0
    assert value(before, "ladder_jobs", kind="train", status="queued") == 1
    assert value(before, "ladder_metrics_database_up") == 1

    headers = bearer(url, "carol")
    assert sign_in(url, "carol", "not her password").status_code == 401
    r = httpx.post(f"{url}/api/v1/assignments", headers=headers, timeout=30)
    assert r.status_code == 201, r.text
    assignment = r.json()
    body = labels_body([f["frame_id"] for f in assignment["frames"]])
    labels_url = f"{url}/api/v1/assignments/{assignment['assignment_id']}/labels"
    assert httpx.post(labels_url, json=body, headers=headers, timeout=30).status_code == 201
    assert httpx.post(labels_url, json=body, headers=headers, timeout=30).status_code == 200
    frame_url = f"{url}{assignment['frames'][0]['image_url']}"
    assert httpx.get(frame_url, headers=headers, timeout=30).status_code == 200
    world.rollout(run_id, "crowd", seed=1)  # taken and given back
    r = httpx.post(f"{url}/api/v1/assignments", headers=headers, timeout=30)
    assert r.status_code == 201, r.text
    release_url = f"{url}/api/v1/assignments/{r.json()['assignment_id']}/release"
    assert httpx.post(release_url, headers=headers, timeout=30).status_code == 204

    after = scrape(url)
    frames = len(assignment["frames"])
    assert value(after, "ladder_labels_total", tier="crowd") == frames
    assert value(after, "ladder_submissions_total", tier="crowd", result="stored") == 1
    assert value(after, "ladder_submissions_total", tier="crowd", result="repeated") == 1
    assert value(after, "ladder_assignment_leases_total", tier="crowd", event="handed_out") == 2
    assert value(after, "ladder_assignment_leases_total", tier="crowd", event="submitted") == 1
    # A released assignment is stored as expired; the releases counter tells them apart.
    assert value(after, "ladder_assignment_leases_total", tier="crowd", event="expired") == 1
    assert value(after, "ladder_assignment_releases_total", tier="crowd") == 1
    assert value(after, "ladder_assignment_leases_open", tier="crowd") == 0
    assert value(after, "ladder_login_failures_total", reason="wrong_credentials") == 1
    route = "/api/v1/assignments/{assignment_id}/labels"
    assert value(after, "ladder_http_requests_total", method="POST", route=route, status="201") == 1
    assert value(after, "ladder_http_requests_total", method="POST", route=route, status="200") == 1
    count = value(after, "ladder_http_request_duration_seconds_count", method="POST", route=route)
    assert count == 2
    frames_route = "/api/v1/frames/{frame_id}.png"  # a series per route, not per frame
    assert value(
        after, "ladder_http_requests_total", method="GET", route=frames_route, status="200"
    )
    assert value(after, "ladder_runs", status="pending") == 1


@pytest.mark.parametrize("backend", ["sqlite"])
def test_an_expired_lease_and_a_throttled_login_are_counted(
    world, server_factory, db_url, tmp_path, monkeypatch
):
    monkeypatch.setenv("LADDER_LOGIN_MAX_FAILURES", "2")
    settings = cheap_settings(tmp_path / "data", db_url, assignment_lease_seconds=1.0)
    server = server_factory(settings)
    world.user("expert", "erin")
    world.rollout(world.run(), "expert")
    headers = bearer(server.url, "erin")
    r = httpx.post(f"{server.url}/api/v1/assignments", headers=headers, timeout=30)
    assert r.status_code == 201, r.text
    assert value(scrape(server.url), "ladder_assignment_leases_open", tier="expert") == 1
    for _ in range(2):
        assert sign_in(server.url, "erin", "wrong").status_code == 401
    assert sign_in(server.url, "erin", "wrong").status_code == 429
    time.sleep(1.2)  # the lease runs out

    samples = scrape(server.url)
    assert value(samples, "ladder_assignment_leases_open", tier="expert") == 0
    assert value(samples, "ladder_assignment_leases_total", tier="expert", event="expired") == 1
    assert value(samples, "ladder_login_failures_total", reason="wrong_credentials") == 2
    assert value(samples, "ladder_login_throttled_total", reason="locked") == 1


@pytest.mark.parametrize("backend", ["sqlite"])
def test_with_a_token_only_its_bearers_read_metrics(world, server_factory, monkeypatch):
    monkeypatch.setenv("LADDER_METRICS_TOKEN", "scrape-me-" + "t" * 20)
    server = server_factory(world.settings)
    r = httpx.get(f"{server.url}/metrics", timeout=10)
    assert r.status_code == 401 and "LADDER_METRICS_TOKEN" in r.json()["detail"]
    wrong = {"Authorization": "Bearer scrape-me"}
    assert httpx.get(f"{server.url}/metrics", headers=wrong, timeout=10).status_code == 401
    right = {"Authorization": "Bearer scrape-me-" + "t" * 20}
    assert value(scrape(server.url, right), "ladder_metrics_database_up") == 1


def test_without_a_token_remote_clients_are_refused(client):
    # TestClient's peer is "testclient", not a loopback address.
    r = client.get("/metrics")
    assert r.status_code == 403
    assert "LADDER_METRICS_TOKEN" in r.json()["detail"]


@pytest.mark.parametrize("backend", ["sqlite"])
def test_json_logs_are_one_json_object_a_line(settings):
    server = start_server(settings, log_level="info", LADDER_LOG_FORMAT="json")
    try:
        assert httpx.get(f"{server.url}/api/v1/runs", timeout=10).status_code == 401
    finally:
        server.process.terminate()
        out, _ = server.process.communicate(timeout=30)
    lines = [line for line in out.decode().splitlines() if line.strip()]
    entries = [json.loads(line) for line in lines]  # every line parses
    assert all({"time", "level", "logger", "message", "pid"} <= set(e) for e in entries)
    assert any("Ladder at" in e["message"] for e in entries)
    access = [e for e in entries if e["logger"] == "uvicorn.access"]
    assert any(e["path"] == "/api/v1/runs" and e["status"] == 401 for e in access), access


def _count_in_a_process(directory) -> None:
    code = (
        "import sys; from pathlib import Path; from backend import metrics; "
        "metrics.enable(Path(sys.argv[1])); metrics.labels_stored('crowd', 5); "
        "metrics.job_finished('train', 'done', 1.5)"
    )
    subprocess.run([sys.executable, "-c", code, str(directory)], check=True, cwd=REPO)


def _totals(directory) -> Samples:
    from prometheus_client import CollectorRegistry
    from prometheus_client.multiprocess import MultiProcessCollector

    registry = CollectorRegistry()
    MultiProcessCollector(registry, path=str(directory))
    return {
        (s.name, frozenset(s.labels.items())): s.value
        for family in registry.collect()
        for s in family.samples
    }


def test_finished_processes_files_are_folded_into_one_archive_with_the_same_totals(tmp_path):
    from backend import metrics

    for _ in range(2):
        _count_in_a_process(tmp_path)
    before = _totals(tmp_path)
    assert value(before, "ladder_labels_total", tier="crowd") == 10
    assert len(list(tmp_path.glob("*.db"))) == 4  # a counter and a histogram file each

    assert metrics.compact_dead_processes(tmp_path) == 4
    assert _totals(tmp_path) == before
    assert sorted(p.name.split("_")[0] for p in tmp_path.glob("*.db")) == ["counter", "histogram"]

    _count_in_a_process(tmp_path)  # the next restart folds into the same archive
    assert metrics.compact_dead_processes(tmp_path) == 2
    after = _totals(tmp_path)
    assert value(after, "ladder_labels_total", tier="crowd") == 15
    train = {"kind": "train", "result": "done"}
    assert value(after, "ladder_job_duration_seconds_count", **train) == 3
    assert value(after, "ladder_job_duration_seconds_sum", **train) == 4.5
    assert len(list(tmp_path.glob("*.db"))) == 2


def test_an_admins_labels_count_for_the_tier_they_labelled_for(world):
    from backend import metrics

    admin = world.user("admin")
    world.rollout(world.run(), "expert")
    stored = metrics.SUBMISSIONS.labels("expert", "stored")._value.get()
    labels = metrics.LABELS.labels("expert")._value.get()
    r = world.client.post("/api/v1/assignments?tier=expert", headers=admin)
    assert r.status_code == 201, r.text
    frames = [f["frame_id"] for f in r.json()["frames"]]
    submit = f"/api/v1/assignments/{r.json()['assignment_id']}/labels"
    assert world.client.post(submit, json=labels_body(frames), headers=admin).status_code == 201
    assert metrics.SUBMISSIONS.labels("expert", "stored")._value.get() == stored + 1
    assert metrics.LABELS.labels("expert")._value.get() == labels + len(frames)
