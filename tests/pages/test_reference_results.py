"""The dashboard's score-vs-cost plot of a live run, with the offline curves of a committed
results.json (the setting LADDER_REFERENCE_RESULTS) drawn beside it, labelled as simulation."""

from __future__ import annotations

import json
import os
from pathlib import Path

from database_support import cheap_settings
from fastapi.testclient import TestClient
from pages_support import person, token

from backend.api.app import create_app
from backend.db.migrate import upgrade


def curve(*points: tuple[float, float]) -> list[dict]:
    return [
        {"cost": c, "score_mean": s, "score_ci95": [max(0, s - 0.2), s + 0.2]} for c, s in points
    ]


def condition(name: str, tiers: list[str], strategy: str | None, points) -> dict:
    return {
        "name": name,
        "tiers": [{"tier": t, "demos": 10} for t in tiers],
        "strategy": strategy,
        "network": "keypoint",
        "seeds": [5000, 5001, 5002],
        "curve": curve(*points),
    }


RESULTS = {
    "preset": "quick",
    "conditions": [
        condition("expert_only", ["sim_expert"], None, [(6, 0.5), (16, 0.9)]),
        condition(
            "hierarchy_analytical_expert",
            ["analytical", "sim_expert"],
            "transfer_agree",
            [(0.06, 0.3), (6.1, 1.0)],
        ),
        condition("crowd_only", ["sim_crowd"], None, [(0.6, 0.2), (1.6, 0.4)]),
    ],
}


def client_with(tmp_path: Path, reference: Path | None) -> TestClient:
    url = f"sqlite:///{tmp_path / 'app.db'}"
    upgrade(url)
    settings = cheap_settings(tmp_path, url).model_copy(update={"reference_results": reference})
    return TestClient(create_app(settings))


def plot(client: TestClient, tiers: list[dict]) -> str:
    person(client.app.state.db, "ad", "admin")
    admin = token(client, "ad")
    run = client.post(
        "/api/v1/runs",
        json={"name": "live", "tiers": tiers, "strategy": "transfer_agree"},
        headers=admin,
    )
    assert run.status_code == 201, run.text
    r = client.get(f"/api/v1/admin/runs/{run.json()['id']}/score-vs-cost.svg", headers=admin)
    assert r.status_code == 200
    return r.text


def test_a_live_run_is_drawn_beside_the_offline_curves_of_its_hierarchy(tmp_path):
    path = tmp_path / "results.json"
    path.write_text(json.dumps(RESULTS))
    with client_with(tmp_path, path) as client:
        svg = plot(client, [{"tier": "analytical", "demos": 10}, {"tier": "expert", "demos": 6}])
    # People's expert tier is matched to its simulated stand-in's offline condition.
    assert "offline hierarchy_analytical_expert (simulation, 3 seeds)" in svg
    assert "offline expert_only (simulation, 3 seeds)" in svg  # the paper's reference, always
    assert "crowd_only" not in svg
    assert "offline SIMULATION results" in svg and "preset quick" in svg
    assert "No policy evaluated yet" not in svg  # the offline curves are there to see


def test_without_the_setting_the_plot_is_the_live_run_alone(tmp_path):
    with client_with(tmp_path, None) as client:
        svg = plot(client, [{"tier": "analytical", "demos": 10}])
    assert "offline" not in svg and "No policy evaluated yet" in svg


def test_an_unreadable_or_changed_results_file_never_fails_the_plot(tmp_path):
    path = tmp_path / "results.json"
    path.write_text("{not json")
    with client_with(tmp_path, path) as client:
        svg = plot(client, [{"tier": "sim_crowd", "demos": 10}])
        assert "reference results results.json unreadable" in svg
        # Fixed on disk: the next plot reads it again (the file's stamp is in the cache key).
        path.write_text(json.dumps(RESULTS))
        os.utime(path, ns=(1, 10**18))
        admin = token(client, "ad")
        r = client.get("/api/v1/admin/runs/1/score-vs-cost.svg", headers=admin)
        assert "offline crowd_only (simulation, 3 seeds)" in r.text
