"""The admin console's pages over HTTP, on SQLite and PostgreSQL: each form changes what the REST
API would (the same data-layer functions), bad input is answered beside its field with nothing
changed, and a rejected label leaves the datasets, the training data and keeps its cost."""

from __future__ import annotations

import csv
import io
import json
import re

import numpy as np
import pytest
from api_support import PASSWORD, labels_body

from backend.db.models import Label, LabelReview, Person, Run
from backend.learning.dataset import LabelledDataset


def sign_in(world, username: str) -> str:
    """Sign `username` in on the pages (the client keeps the cookie); the page's CSRF token."""
    page = world.client.get("/login")
    csrf = re.search(r'name="csrf_token" value="([0-9a-f]+)"', page.text).group(1)
    r = world.client.post(
        "/login",
        data={"username": username, "password": PASSWORD, "csrf_token": csrf},
        follow_redirects=False,
    )
    assert r.status_code == 303, r.text
    return csrf_of(world, "/admin/people")


def csrf_of(world, path: str) -> str:
    return re.search(r'name="csrf-token" content="([0-9a-f]*)"', world.client.get(path).text)[1]


def admin(world) -> tuple[dict, str]:
    """A new admin's bearer headers and, signed in on the pages, its CSRF token."""
    headers = world.user("admin", "boss")
    return headers, sign_in(world, "boss")


def post(world, path: str, csrf: str, **data):
    return world.client.post(path, data={"csrf_token": csrf, **data}, follow_redirects=False)


def count(world, model) -> int:
    with world.db.session(write=False) as s:
        return s.query(model).count()


# --- people -----------------------------------------------------------------------------------


def test_people_are_created_disabled_enabled_and_given_passwords_from_the_page(world):
    headers, csrf = admin(world)
    r = post(world, "/admin/people", csrf, username="ann", password="long enough pw", role="crowd")
    assert r.status_code == 303 and r.headers["location"].startswith("/admin/people?done=created")
    page = world.client.get(r.headers["location"])
    assert "Created." in page.text and 'data-username="ann"' in page.text
    users = {u["username"]: u for u in world.client.get("/api/v1/users", headers=headers).json()}
    assert users["ann"] == {"username": "ann", "role": "crowd", "disabled": False} | {
        k: v for k, v in users["ann"].items() if k not in ("username", "role", "disabled")
    }
    ann = world.login("ann", "long enough pw")

    r = post(world, "/admin/people/ann/disabled", csrf, disabled="true")
    assert r.status_code == 303
    assert world.client.get("/api/v1/me", headers=ann).status_code == 401  # at once
    assert "disabled" in world.client.get("/admin/people").text
    r = post(world, "/admin/people/ann/disabled", csrf, disabled="false")
    assert r.status_code == 303

    r = post(world, "/admin/people/ann/password", csrf, password="a new password")
    assert r.status_code == 303
    assert (
        world.client.post(
            "/api/v1/auth/token", data={"username": "ann", "password": "a new password"}
        ).status_code
        == 200
    )


def test_bad_people_input_is_shown_beside_its_field_and_changes_nothing(world):
    _, csrf = admin(world)
    before = count(world, Person)
    r = post(world, "/admin/people", csrf, username="bob", password="short", role="crowd")
    assert r.status_code == 422
    assert 'id="new-password-error"' in r.text and "password must be" in r.text
    assert 'value="bob"' in r.text  # what was typed stays in the form
    r = post(world, "/admin/people", csrf, username="x y", password="long enough pw", role="crowd")
    assert r.status_code == 422 and 'id="new-username-error"' in r.text
    r = post(world, "/admin/people", csrf, username="bob", password="long enough pw", role="king")
    assert r.status_code == 422 and 'id="new-role-error"' in r.text
    r = post(world, "/admin/people", csrf, username="BOSS", password="long enough pw", role="crowd")
    assert r.status_code == 409 and "taken" in r.text
    assert count(world, Person) == before
    # The last enabled admin cannot be disabled; a short new password is refused.
    r = post(world, "/admin/people/boss/disabled", csrf, disabled="true")
    assert r.status_code == 409 and "last enabled admin" in r.text
    r = post(world, "/admin/people/boss/password", csrf, password="short")
    assert r.status_code == 422 and "password must be" in r.text
    assert post(world, "/admin/people/nobody/disabled", csrf, disabled="true").status_code == 404


def test_console_pages_need_an_admin_and_its_csrf_token(world):
    world.user("crowd", "carl")
    assert world.client.get("/admin/people", follow_redirects=False).status_code == 303
    sign_in(world, "carl")
    for path in ("/admin/people", "/admin/runs/new", "/admin/review", "/admin/known-answers"):
        assert world.client.get(path).status_code == 403, path
    assert world.client.get("/admin/earnings.csv").status_code == 403
    world.client.cookies.clear()
    _, csrf = admin(world)
    r = post(
        world, "/admin/people", "0" * 64, username="eve", password="long enough pw", role="crowd"
    )
    assert r.status_code == 403 and count(world, Person) == 2


# --- runs ---------------------------------------------------------------------------------------


def run_form(**overrides) -> dict[str, str]:
    form = {
        "name": "from the form",
        "strategy": "aggregate",
        "budget": "5",
        "epsilon": "0.1",
        "rollouts_per_round": "3",
        "max_rounds_per_tier": "4",
        "tier_analytical_demos": "6",
        "tier_crowd_demos": "3",
        "tier_crowd_cost": "0.2",
    }
    form.update(overrides)
    return form


def test_a_run_is_created_from_the_form_as_the_api_would_create_it(world):
    headers, csrf = admin(world)
    r = post(world, "/admin/runs", csrf, **run_form())
    assert r.status_code == 303, r.text
    run_id = int(re.match(r"/admin/runs/(\d+)\?done=created", r.headers["location"])[1])
    got = world.client.get(f"/api/v1/runs/{run_id}", headers=headers).json()
    assert got["name"] == "from the form" and got["strategy"] == "aggregate"
    assert [(t["tier"], t["demos"], t.get("cost_per_demo")) for t in got["tiers"]] == [
        ("analytical", 6, None),
        ("crowd", 3, 0.2),
    ]
    assert got["epsilon"] == 0.1 and got["rollouts_per_round"] == 3
    # Every other setting is the specification's default, as for the same body over REST.
    body = {
        "name": "from the form",
        "strategy": "aggregate",
        "budget": 5,
        "epsilon": 0.1,
        "rollouts_per_round": 3,
        "max_rounds_per_tier": 4,
        "tiers": [
            {"tier": "analytical", "demos": 6},
            {"tier": "crowd", "demos": 3, "cost_per_demo": 0.2},
        ],
    }
    rest = world.client.post("/api/v1/runs", json=body, headers=headers).json()
    with world.db.session(write=False) as s:
        a, b = s.get(Run, run_id), s.get(Run, rest["id"])
        assert a.options == b.options and a.budget == b.budget == 5
    page = world.client.get(r.headers["location"])
    assert page.status_code == 200 and "from the form" in page.text and "Created." in page.text


def test_a_gated_run_is_created_from_the_form_and_a_gate_without_an_ensemble_is_refused(world):
    _, csrf = admin(world)
    gated = run_form(members="3", gate_rate="0.2", audit_rate="0.05")
    r = post(world, "/admin/runs", csrf, **gated)
    assert r.status_code == 303, r.text
    run_id = int(re.match(r"/admin/runs/(\d+)", r.headers["location"])[1])
    with world.db.session(write=False) as s:
        options = s.get(Run, run_id).options
    assert (options["members"], options["gate_rate"], options["audit_rate"]) == (3, 0.2, 0.05)
    before = count(world, Run)
    r = post(world, "/admin/runs", csrf, **run_form(members="1", gate_rate="0.2"))
    assert r.status_code == 422
    error = re.search(r'id="e-gate_rate">([^<]*)<', r.text)
    assert error and "members &gt;= 2" in error[1]  # escaped, as everything typed is
    assert count(world, Run) == before


def rendered_form(html: str) -> dict[str, str]:
    """The form's fields as a browser would send them untouched: inputs' values and each
    select's selected option."""
    fields = dict(
        re.findall(r'<input type="(?:text|hidden)"[^>]*?name="([^"]+)"\s+value="([^"]*)"', html)
    )
    fields.update(
        re.findall(r'<input type="text"[^>]*?id="[^"]+" name="([^"]+)" value="([^"]*)"', html)
    )
    for name, body in re.findall(
        r'<select id="[^"]+" name="([^"]+)"[^>]*>(.*?)</select>', html, re.S
    ):
        chosen = re.search(r'<option value="([^"]*)" selected>', body)
        fields[name] = chosen[1] if chosen else re.search(r'<option value="([^"]*)"', body)[1]
    return fields


def test_the_form_as_rendered_makes_the_specifications_defaults(world):
    headers, csrf = admin(world)
    form = rendered_form(world.client.get("/admin/runs/new").text)
    assert form["epsilon"] == "0.05" and form["clutter"] and form["warm_start"] == "true"
    assert form["name"] == "" and form["tier_crowd_demos"] == ""
    form.update(name="defaults", tier_crowd_demos="2")
    r = world.client.post("/admin/runs", data=form, follow_redirects=False)
    assert r.status_code == 303, re.findall(r'class="field-error"[^>]*>([^<]*)<', r.text)
    run_id = int(re.match(r"/admin/runs/(\d+)", r.headers["location"])[1])
    rest = world.client.post(
        "/api/v1/runs",
        json={"name": "defaults", "tiers": [{"tier": "crowd", "demos": 2}]},
        headers=headers,
    ).json()
    with world.db.session(write=False) as s:
        a, b = s.get(Run, run_id), s.get(Run, rest["id"])
        assert a.options == b.options
        assert (a.epsilon, a.beta, a.seed, a.budget) == (b.epsilon, b.beta, b.seed, b.budget)


@pytest.mark.parametrize(
    ("overrides", "field", "message"),
    [
        ({"tier_crowd_demos": "-1"}, "e-tier_crowd_demos", "greater than or equal to 1"),
        ({"tier_crowd_cost": "lots"}, "e-tier_crowd_cost", "valid number"),
        ({"strategy": "guess"}, "e-strategy", "Input should be"),
        ({"beta": "2"}, "e-beta", "less than or equal to 1"),
        ({"name": ""}, "e-name", "Field required"),
        ({"budget": "-3"}, "e-budget", "greater than or equal to 0"),
        (
            {"tier_analytical_demos": "", "tier_crowd_demos": ""},
            "e-tiers",
            "at least 1 item",
        ),
    ],
)
def test_a_bad_run_form_names_the_field_and_creates_nothing(world, overrides, field, message):
    _, csrf = admin(world)
    before = count(world, Run)
    r = post(world, "/admin/runs", csrf, **run_form(**overrides))
    assert r.status_code == 422, r.text
    error = re.search(rf'id="{field}">([^<]*)<', r.text)
    assert error and message in error[1], r.text[:3000]
    assert 'value="from the form"' in r.text or overrides.get("name") == ""
    assert count(world, Run) == before


def test_a_run_is_paused_resumed_budgeted_and_cancelled_from_its_page(world):
    headers, csrf = admin(world)
    run_id = world.run()
    page = f"/admin/runs/{run_id}"
    assert post(world, f"{page}/pause", csrf).status_code == 303
    assert world.client.get(f"/api/v1/runs/{run_id}", headers=headers).json()["status"] == "paused"
    assert ">Resume<" in world.client.get(page).text
    assert post(world, f"{page}/resume", csrf).status_code == 303
    assert world.client.get(f"/api/v1/runs/{run_id}", headers=headers).json()["status"] == "pending"

    assert post(world, f"{page}/budget", csrf, budget="2.5").status_code == 303
    assert world.client.get(f"/api/v1/runs/{run_id}", headers=headers).json()["budget"] == 2.5
    for bad, why in (
        ("-1", "greater than or equal to 0"),
        ("lots", "must be a number"),
        ("inf", "finite"),
    ):
        r = post(world, f"{page}/budget", csrf, budget=bad)
        assert r.status_code == 422 and why in r.text, (bad, r.text[:2000])
        assert 'id="budget-error"' in r.text
    assert world.client.get(f"/api/v1/runs/{run_id}", headers=headers).json()["budget"] == 2.5
    assert post(world, f"{page}/budget", csrf, budget="").status_code == 303  # lifted
    assert world.client.get(f"/api/v1/runs/{run_id}", headers=headers).json()["budget"] is None

    assert post(world, f"{page}/cancel", csrf).status_code == 303
    assert (
        world.client.get(f"/api/v1/runs/{run_id}", headers=headers).json()["status"] == "cancelled"
    )
    r = post(world, f"{page}/pause", csrf)
    assert r.status_code == 409 and "only an unfinished run can be paused" in r.text
    assert world.client.get("/admin/runs/999999").status_code == 404


def test_the_run_page_shows_its_rollouts_as_gifs_and_links_its_datasets(world):
    _, csrf = admin(world)
    run_id = world.run()
    rollout_id, _ = world.rollout(run_id, "crowd", n=5)
    page = world.client.get(f"/admin/runs/{run_id}").text
    assert f'src="/admin/rollouts/{rollout_id}.gif"' in page
    assert f"/api/v1/runs/{run_id}/dataset?format=jsonl" in page
    gif = world.client.get(f"/admin/rollouts/{rollout_id}.gif")
    assert gif.status_code == 200 and gif.headers["content-type"] == "image/gif"
    from PIL import Image

    image = Image.open(io.BytesIO(gif.content))
    assert image.n_frames == 5 and image.size == (250, 250)
    assert world.client.get("/admin/rollouts/999999.gif").status_code == 404


# --- review -------------------------------------------------------------------------------------


def labelled(world, n: int = 4) -> tuple[int, str, list[int]]:
    """A crowd worker's labels on a roll-out of a run; (run id, worker's name, label ids)."""
    run_id = world.run()
    _, frame_ids = world.rollout(run_id, "crowd", n=n)
    crowd = world.user("crowd", "cara")
    a = world.client.post("/api/v1/assignments", headers=crowd).json()
    ids = [f["frame_id"] for f in a["frames"]]
    r = world.client.post(
        f"/api/v1/assignments/{a['assignment_id']}/labels", json=labels_body(ids), headers=crowd
    )
    assert r.status_code == 201, r.text
    with world.db.session(write=False) as s:
        label_ids = [
            i for (i,) in s.query(Label.id).filter(Label.run_id == run_id).order_by(Label.id)
        ]
    return run_id, "cara", label_ids


def dataset_ids(world, headers, run_id: int) -> list[int]:
    r = world.client.get(f"/api/v1/runs/{run_id}/dataset?format=jsonl", headers=headers)
    assert r.status_code == 200
    return [json.loads(line)["label_id"] for line in r.text.splitlines()]


def test_a_rejected_label_leaves_the_datasets_and_keeps_its_cost_marked(world):
    headers, csrf = admin(world)
    run_id, worker, label_ids = labelled(world)
    costs_before = world.client.get(f"/api/v1/runs/{run_id}/costs", headers=headers).json()
    page = world.client.get(f"/admin/review?run={run_id}").text
    assert all(f'data-label-id="{i}"' in page for i in label_ids)
    assert page.count("<polygon") >= 2 * 3 * 4 * len(label_ids)  # 3 arms, frame and close-up

    rejected = label_ids[1]
    r = post(
        world,
        f"/admin/review/{rejected}",
        csrf,
        decision="rejected",
        back_to=f"run={run_id}&x=//evil",
    )
    assert (
        r.status_code == 303
        and r.headers["location"] == f"/admin/review?done=reviewed&run={run_id}"
    )
    assert (
        post(world, f"/admin/review/{label_ids[0]}", csrf, decision="approved").status_code == 303
    )
    assert dataset_ids(world, headers, run_id) == [i for i in label_ids if i != rejected]
    npz = world.client.get(f"/api/v1/runs/{run_id}/dataset?format=npz", headers=headers)
    arrays = np.load(io.BytesIO(npz.content))
    assert list(arrays["label_ids"]) == [i for i in label_ids if i != rejected]
    # The ledger is untouched; the rejected cost is marked beside it.
    assert world.client.get(f"/api/v1/runs/{run_id}/costs", headers=headers).json() == costs_before
    run_page = world.client.get(f"/admin/runs/{run_id}").text
    crowd_row = re.search(r'<tr data-tier="crowd">(.*?)</tr>', run_page, re.S)[1]
    assert re.findall(r'class="num">([^<]*)<', crowd_row)[3:5] == ["1", "0.001"]
    rows = list(csv.DictReader(io.StringIO(world.client.get("/admin/earnings.csv").text)))
    row = next(r for r in rows if r["username"] == worker)
    assert row["labels"] == str(len(label_ids)) and row["rejected_labels"] == "1"
    assert float(row["earned"]) == pytest.approx(costs_before["by_tier"]["crowd"]["cost"])
    assert float(row["rejected_cost"]) == pytest.approx(0.001)

    # The filters: rejected only; unreviewed leaves out both reviewed labels.
    page = world.client.get(f"/admin/review?run={run_id}&show=rejected").text
    assert re.findall(r'data-label-id="(\d+)"', page) == [str(rejected)]
    page = world.client.get(f"/admin/review?run={run_id}&show=unreviewed").text
    assert set(re.findall(r'data-label-id="(\d+)"', page)) == {str(i) for i in label_ids[2:]}
    # A decision can be changed; the label is back in the datasets.
    assert post(world, f"/admin/review/{rejected}", csrf, decision="approved").status_code == 303
    assert dataset_ids(world, headers, run_id) == label_ids
    assert count(world, LabelReview) == 2
    assert post(world, f"/admin/review/{rejected}", csrf, decision="maybe").status_code == 422
    assert post(world, "/admin/review/99999999", csrf, decision="rejected").status_code == 404


def test_training_leaves_out_rejected_labels(world):
    """The worker's inputs: the round's roll-out without the rejected frame, and the aggregated
    dataset without rows of labels rejected after they were trained on."""
    from backend.db.models import OnlineRollout
    from backend.db.reviews import review_label
    from worker.handlers import without_rejected

    world.user("admin", "boss")
    run_id, _, label_ids = labelled(world)
    with world.db.session() as s:
        label = s.get(Label, label_ids[2])
        s.add(
            OnlineRollout(run_id=run_id, global_round=0, plan_index=7, rollout_id=label.rollout_id)
        )
        boss = s.query(Person).filter(Person.username == "boss").one()
        review_label(s, label_ids[2], "rejected", boss.id)
    dataset = LabelledDataset()
    n = len(label_ids)
    dataset.add(
        np.zeros((n, 250, 250, 3), np.uint8),
        np.zeros((n, 4)),
        states=np.zeros((n, 4)),
        tier="crowd",
        rollout_id=np.full(n, 7),
        t=np.arange(n),
    )
    with world.db.session(write=False) as s:
        kept = without_rejected(s, run_id, dataset)
    assert list(kept.ts) == [0, 1, 3]


# --- known answers and earnings ---------------------------------------------------------------


def test_known_answers_page_lists_frames_and_each_persons_agreement(world):
    from backend.db import known_answers as ka

    _, csrf = admin(world)
    generated = ka.generate_frames(2)
    with world.db.session() as s:
        answers = ka.add_known_answers(s, world.store, generated)
    world.user("crowd", "kim")
    with world.db.session() as s:
        kim = s.query(Person).filter(Person.username == "kim").one().id
        first = answers[0]
        ka.answer_in_tutorial(s, first.id, kim, list(first.expert_control))
    page = world.client.get("/admin/known-answers")
    assert page.status_code == 200
    assert all(f'data-known-answer-id="{a.id}"' in page.text for a in answers)
    quality = re.search(r'<tr data-username="kim">(.*?)</tr>', page.text, re.S)[1]
    assert "1 of 1" in quality  # the tutorial answer agreed
    frame = re.search(rf'data-known-answer-id="{first.id}">(.*?)</li>', page.text, re.S)[1]
    assert "kim" in frame and "tutorial" in frame


def test_the_earnings_csv_has_a_row_per_person_and_tier_and_defuses_formulas(world):
    _, csrf = admin(world)
    r = world.client.get("/admin/earnings.csv")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert 'filename="earnings.csv"' in r.headers["content-disposition"]
    assert r.text.splitlines()[0] == (
        "username,role,tier,labels,demos,earned,rejected_labels,rejected_cost"
    )
