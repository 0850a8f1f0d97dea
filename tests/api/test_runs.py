"""Runs, their costs and scores, dataset exports and policy downloads through HTTP."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import torch
from api_support import labels_body, rendered_frames

from backend.db.labelling import record_programmatic_labels
from backend.db.policies import add_evaluation, add_policy_version, policy_store

DEMO = {
    "name": "demo",
    "tiers": [
        {"tier": "analytical", "demos": 100},
        {"tier": "crowd", "demos": 60},
        {"tier": "expert", "demos": 60},
    ],
    "strategy": "transfer_agree",
    "epsilon": 0.05,
    "rollouts_per_round": 10,
    "seed": 0,
}


def test_admin_creates_a_run_that_starts_pending_at_its_first_tier(world):
    admin = world.user("admin")
    r = world.client.post("/api/v1/runs", json=DEMO, headers=admin)
    assert r.status_code == 201
    run = r.json()
    assert run["status"] == "pending" and run["current_tier"] == "analytical" and run["round"] == 0
    assert [t["tier"] for t in run["tiers"]] == ["analytical", "crowd", "expert"]
    assert run["strategy"] == "transfer_agree"
    assert world.client.get(f"/api/v1/runs/{run['id']}", headers=admin).json() == run
    assert [x["id"] for x in world.client.get("/api/v1/runs", headers=admin).json()] == [run["id"]]


def test_missing_optional_settings_take_defaults(world):
    r = world.client.post(
        "/api/v1/runs",
        json={"name": "min", "tiers": [{"tier": "expert", "demos": 3}]},
        headers=world.user("admin"),
    )
    assert r.status_code == 201
    run = r.json()
    assert (run["strategy"], run["epsilon"], run["rollouts_per_round"], run["seed"]) == (
        "transfer_agree",
        0.05,
        10,
        0,
    )
    assert run["beta"] == 0.0 and run["budget"] is None and run["max_rounds_per_tier"] == 10


@pytest.mark.parametrize(
    "change",
    [
        {"tiers": []},
        {"tiers": [{"tier": "wizard", "demos": 1}]},
        {"tiers": [{"tier": "crowd", "demos": 0}]},
        {"tiers": [{"tier": "crowd", "demos": 1}, {"tier": "crowd", "demos": 2}]},
        {"strategy": "guess"},
        {"epsilon": -1},
        {"beta": 1.5},
        {"rollouts_per_round": 0},
        {"name": ""},
        {"options": {"lr": float("nan")}},
        {"options": {"members": 0}},
        {"options": {"network": "paper", "members": 3}},  # an ensemble is of keypoint networks
        {"options": {"network": "paper", "shift": 4}},  # augmentation of keypoint networks
        {"options": {"shift": 17}},
        {"colour": "red"},
    ],
)
def test_invalid_runs_are_422(world, change):
    r = world.client.post(
        "/api/v1/runs",
        content=json.dumps({**DEMO, **change}),
        headers={**world.user("admin"), "Content-Type": "application/json"},
    )
    assert r.status_code == 422, r.text
    assert "detail" in r.json()


def test_a_run_labelled_per_state_is_created_with_its_routing_settings(world):
    body = {
        "name": "routed",
        "tiers": [{"tier": "sim_expert", "demos": 4}],
        "routes": ["analytical", "sim_crowd"],
        "members": 3,
        "gate_rate": 0.2,
        "audit_rate": 0.1,
    }
    r = world.client.post("/api/v1/runs", json=body, headers=world.user("admin"))
    assert r.status_code == 201, r.text
    run = world.client.get(f"/api/v1/runs/{r.json()['id']}", headers=world.user("admin")).json()
    assert run["tiers"][0]["tier"] == "sim_expert"


def test_routes_beneath_a_hierarchy_of_two_tiers_are_refused_and_nothing_is_stored(world):
    body = {
        "name": "routed two tiers",
        "tiers": [{"tier": "crowd", "demos": 4}, {"tier": "expert", "demos": 4}],
        "routes": ["analytical"],
    }
    before = world.client.get("/api/v1/runs", headers=world.user("admin")).json()
    r = world.client.post("/api/v1/runs", json=body, headers=world.user("admin"))
    assert r.status_code == 422, r.text
    assert "one-tier run" in r.text
    assert world.client.get("/api/v1/runs", headers=world.user("admin")).json() == before


def detail_fields(response) -> set[str]:
    """The fields a 422 names (FastAPI's detail: [{"loc": ["body", field, ...], ...}])."""
    return {str(e["loc"][1]) for e in response.json()["detail"] if len(e["loc"]) > 1}


def test_a_run_that_could_not_run_is_422_naming_every_bad_field_at_once(world):
    body = {
        **DEMO,  # crowd and expert tiers: people cannot drive a roll-out, so β must be 0
        "beta": 0.5,
        "optimizer": "bogus",
        "iterations": -3,
        "max_rounds_per_tier": 0,
        "seed": 2**32,
        "clutter": [5, 2],
    }
    r = world.client.post("/api/v1/runs", json=body, headers=world.user("admin"))
    assert r.status_code == 422, r.text
    assert detail_fields(r) == {
        "beta",
        "optimizer",
        "iterations",
        "max_rounds_per_tier",
        "seed",
        "clutter",
    }
    assert "people" in json.dumps(r.json())
    # The same settings under `options` (where training settings used to go) are refused alike.
    r = world.client.post(
        "/api/v1/runs",
        json={**DEMO, "options": {"optimizer": "bogus", "iterations": -3, "epochs": 0}},
        headers=world.user("admin"),
    )
    assert r.status_code == 422, r.text
    assert detail_fields(r) == {"optimizer", "iterations", "epochs"}
    with world.db.session(write=False) as session:
        from backend.db.runs import list_runs

        assert list_runs(session) == []


def test_training_settings_are_fields_stored_with_the_specs_defaults(world):
    from backend.learning.spec import RunSpec

    admin = world.user("admin")
    body = {**DEMO, "network": "paper", "epochs": 5, "optimizer": "sgd", "warm_start": False}
    r = world.client.post("/api/v1/runs", json=body, headers=admin)
    assert r.status_code == 201, r.text
    run = r.json()
    stored = run["options"]
    assert (stored["network"], stored["epochs"], stored["optimizer"], stored["warm_start"]) == (
        "paper",
        5.0,
        "sgd",
        False,
    )
    # Everything not given is the one spec's default, stored with the run.
    defaults = RunSpec(name="x", tiers=[{"tier": "crowd", "demos": 1}])
    assert stored["batch_size"] == defaults.batch_size
    assert stored["learning_rate"] == defaults.learning_rate
    # The old place still works, and the largest seed of the unsigned range is a seed.
    r = world.client.post(
        "/api/v1/runs",
        json={**DEMO, "seed": 2**32 - 1, "options": {"epochs": 2, "eval_configs": 3}},
        headers=admin,
    )
    assert r.status_code == 201, r.text
    assert r.json()["seed"] == 2**32 - 1
    assert (r.json()["options"]["epochs"], r.json()["options"]["eval_configs"]) == (2.0, 3)
    got = world.client.get(f"/api/v1/runs/{r.json()['id']}", headers=admin).json()
    assert got["seed"] == 2**32 - 1


@pytest.mark.parametrize("role", ["crowd", "expert"])
def test_people_may_read_runs_but_only_admins_create_them_or_see_money(world, role):
    admin, person = world.user("admin"), world.user(role)
    run_id = world.client.post("/api/v1/runs", json=DEMO, headers=admin).json()["id"]
    assert world.client.post("/api/v1/runs", json=DEMO, headers=person).status_code == 403
    assert world.client.get("/api/v1/runs", headers=person).status_code == 200
    assert world.client.get(f"/api/v1/runs/{run_id}", headers=person).status_code == 200
    for tail in ("costs", "scores", "dataset", "policies/1"):
        assert world.client.get(f"/api/v1/runs/{run_id}/{tail}", headers=person).status_code == 403
    for path in ("/api/v1/runs", f"/api/v1/runs/{run_id}", f"/api/v1/runs/{run_id}/costs"):
        assert world.client.get(path).status_code == 401


def test_unknown_runs_are_404(world):
    admin = world.user("admin")
    for tail in ("", "/costs", "/scores", "/dataset", "/dataset?format=npz", "/policies/1"):
        r = world.client.get(f"/api/v1/runs/424242{tail}", headers=admin)
        assert r.status_code == 404, tail
        assert "detail" in r.json()


def test_costs_are_derived_from_the_ledger_per_tier(world):
    run_id = world.run()
    rollout_id, _ = world.rollout(run_id, None)
    with world.db.session() as session:
        record_programmatic_labels(
            session, run_id, rollout_id, "analytical", [[0.0] * 4] * 100, "k"
        )
        # The same key again: no second charge.
        record_programmatic_labels(
            session, run_id, rollout_id, "analytical", [[0.0] * 4] * 100, "k"
        )
    world.rollout(run_id, "crowd", seed=1)
    crowd = world.user("crowd")
    a = world.client.post("/api/v1/assignments", headers=crowd).json()
    world.client.post(
        f"/api/v1/assignments/{a['assignment_id']}/labels",
        json=labels_body([f["frame_id"] for f in a["frames"]]),
        headers=crowd,
    )
    costs = world.client.get(f"/api/v1/runs/{run_id}/costs", headers=world.user("admin")).json()
    assert costs["by_tier"] == {
        "analytical": {"labels": 100, "demos": 1, "cost": pytest.approx(0.01)},
        "crowd": {"labels": 100, "demos": 1, "cost": pytest.approx(0.1)},
        "expert": {"labels": 0, "demos": 0, "cost": 0.0},
    }
    assert costs["total"] == pytest.approx(0.11)


def test_scores_list_each_evaluated_policy_in_order(world):
    run_id = world.run()
    store = policy_store(world.settings.policies_dir)
    with world.db.session() as session:
        for version, outcomes in ((1, [0, 1, 2, 1]), (2, [2, 2, 1, 2])):
            add_policy_version(session, run_id, "analytical", version - 1, b"w%d" % version, store)
            add_evaluation(session, run_id, version, outcomes, cumulative_cost=version * 0.5)
    scores = world.client.get(f"/api/v1/runs/{run_id}/scores", headers=world.user("admin")).json()
    assert [s["policy_version"] for s in scores] == [1, 2]
    assert scores[0] | {"created_at": None} == {
        "policy_version": 1,
        "tier": "analytical",
        "round": 0,
        "cumulative_cost": 0.5,
        "score": 1.0,
        "score_fraction": 0.5,
        "outcomes": [0, 1, 2, 1],
        "created_at": None,
    }
    assert scores[1]["score"] == pytest.approx(1.75)


def _labelled_run(world) -> tuple[int, list[int], list[int]]:
    """A run with one crowd-labelled and one analytical-labelled roll-out of 100 frames."""
    run_id = world.run()
    crowd_rollout, _ = world.rollout(run_id, "crowd")
    auto_rollout, _ = world.rollout(run_id, None, seed=1)
    with world.db.session() as session:
        record_programmatic_labels(
            session, run_id, auto_rollout, "analytical", [[0.01, 0.0, 0.0, 0.0]] * 100, "auto"
        )
    crowd = world.user("crowd", "carla")
    a = world.client.post("/api/v1/assignments", headers=crowd).json()
    world.client.post(
        f"/api/v1/assignments/{a['assignment_id']}/labels",
        json=labels_body([f["frame_id"] for f in a["frames"]], [0.1, -0.01, 0.0, 0.0]),
        headers=crowd,
    )
    return run_id, [crowd_rollout], [auto_rollout]


def test_dataset_streams_json_lines_one_per_label(world):
    run_id, crowd_rollouts, _ = _labelled_run(world)
    admin = world.user("admin")
    with world.client.stream("GET", f"/api/v1/runs/{run_id}/dataset", headers=admin) as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("application/x-ndjson")
        lines = [json.loads(line) for line in r.iter_lines() if line]
    assert len(lines) == 200
    crowd = [x for x in lines if x["tier"] == "crowd"]
    assert len(crowd) == 100
    first = crowd[0]
    assert set(first) >= {
        "label_id", "frame_id", "rollout_id", "t", "tier", "labeller", "control", "state",
        "image_url", "cost", "created_at",
    }  # fmt: skip
    assert first["labeller"] == "carla" and first["rollout_id"] == crowd_rollouts[0]
    assert first["control"] == [0.1, -0.01, 0.0, 0.0]
    assert first["cost"] == pytest.approx(0.001)
    assert first["image_url"] == f"/api/v1/frames/{first['frame_id']}.png"
    assert [x["t"] for x in crowd] == list(range(100))
    only = world.client.get(f"/api/v1/runs/{run_id}/dataset?tier=analytical", headers=admin)
    rows = [json.loads(line) for line in only.text.splitlines()]
    assert {x["tier"] for x in rows} == {"analytical"} and len(rows) == 100
    assert rows[0]["labeller"] == "analytical"


def test_dataset_as_npz_holds_the_frames_and_labels(world):
    run_id, _, auto_rollouts = _labelled_run(world)
    admin = world.user("admin")
    r = world.client.get(f"/api/v1/runs/{run_id}/dataset?format=npz", headers=admin)
    assert r.status_code == 200
    data = np.load(io.BytesIO(r.content))
    assert data["images"].shape == (200, 250, 250, 3) and data["images"].dtype == np.uint8
    assert data["controls"].shape == (200, 4) and data["controls"].dtype == np.float32
    assert sorted(set(data["tiers"].tolist())) == ["analytical", "crowd"]
    analytical = data["tiers"] == "analytical"
    assert set(data["rollout_ids"][analytical].tolist()) == set(auto_rollouts)
    assert data["t"][analytical].tolist() == list(range(100))
    frames = rendered_frames(1, 100)
    assert np.array_equal(data["images"][analytical][7], frames[7].image)
    np.testing.assert_allclose(data["controls"][analytical][0], [0.01, 0, 0, 0], rtol=1e-6)
    crowd_only = world.client.get(
        f"/api/v1/runs/{run_id}/dataset?format=npz&tier=crowd", headers=admin
    )
    assert np.load(io.BytesIO(crowd_only.content))["images"].shape[0] == 100


def test_an_empty_dataset_is_valid_in_both_formats(world):
    run_id = world.run()
    admin = world.user("admin")
    assert world.client.get(f"/api/v1/runs/{run_id}/dataset", headers=admin).text == ""
    r = world.client.get(f"/api/v1/runs/{run_id}/dataset?format=npz", headers=admin)
    assert np.load(io.BytesIO(r.content))["images"].shape == (0, 250, 250, 3)


def test_bad_dataset_parameters_are_422(world):
    run_id = world.run()
    admin = world.user("admin")
    for query in ("format=csv", "tier=wizard"):
        assert (
            world.client.get(f"/api/v1/runs/{run_id}/dataset?{query}", headers=admin).status_code
            == 422
        )


def test_policy_download_is_a_loadable_state_dict(world):
    run_id = world.run()
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 5, 11), torch.nn.ReLU())
    buffer = io.BytesIO()
    torch.save(net.state_dict(), buffer)
    with world.db.session() as session:
        add_policy_version(
            session,
            run_id,
            "analytical",
            0,
            buffer.getvalue(),
            policy_store(world.settings.policies_dir),
        )
    r = world.client.get(f"/api/v1/runs/{run_id}/policies/1", headers=world.user("admin"))
    assert r.status_code == 200
    assert r.headers["content-type"] == "application/octet-stream"
    state = torch.load(io.BytesIO(r.content), weights_only=True)
    assert torch.equal(state["0.weight"], net.state_dict()["0.weight"])
    missing = world.client.get(f"/api/v1/runs/{run_id}/policies/2", headers=world.user("admin"))
    assert missing.status_code == 404
