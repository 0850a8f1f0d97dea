"""The admin console's pages in Chromium: each one worked with the keyboard alone and laid out
at 375 px wide, with screenshots for docs/pages.md."""

from __future__ import annotations

import csv
import io
import tarfile
import uuid

import pytest
from browser_helpers import (
    PASSWORD,
    PHONE,
    no_sideways_scroll,
    screenshot,
    sign_in,
    simulated_frames,
)

from backend.db.labelling import record_programmatic_labels
from backend.db.models import Label, RunLoop
from backend.db.policies import add_evaluation, add_policy_version, policy_store
from backend.db.rollouts import create_rollout

pytestmark = pytest.mark.browser


def press_on(page, locator, key: str = "Enter") -> None:
    """Reach a control by focus and act on it with the keyboard (no click)."""
    locator.focus()
    page.keyboard.press(key)


def type_into(page, locator, text: str) -> None:
    locator.focus()
    page.keyboard.press("Control+a")
    page.keyboard.type(text)


def label_through_the_api(server, username: str) -> None:
    r = server.api("POST", "/assignments", username)
    assert r.status_code == 201, r.text
    a = r.json()
    labels = [{"frame_id": f["frame_id"], "control": [0.1, 0.008, 0.0, 0.0]} for f in a["frames"]]
    path = f"/assignments/{a['assignment_id']}/labels"
    assert server.api("POST", path, username, json={"labels": labels}).status_code == 201


def run_with_history(server, data) -> int:
    """A run two rounds in: analytical labels, a crowd roll-out labelled, two evaluations and the
    rounds' history as the worker keeps it."""
    run_id = data.run(name="console demo")
    frames = simulated_frames(12, 1)
    with server.db.session() as s:
        rollout = create_rollout(s, run_id, 0, None, frames, server.store, tier="analytical")
        controls = [f.policy_control for f in frames]
        record_programmatic_labels(s, run_id, rollout.id, "analytical", controls, f"c:{rollout.id}")
        store = policy_store(server.settings.policies_dir)
        v1 = add_policy_version(s, run_id, "analytical", 1, b"w1", store).version
        add_evaluation(s, run_id, v1, [0, 1, 0, 2, 1])
        history = [
            {
                "tier": "analytical",
                "round": 1,
                "global_round": 1,
                "demos": 1,
                "labels": 12,
                "loss": 0.21,
                "cost": 0.01,
                "cumulative_cost": 0.01,
                "policy_version": 1,
                "dataset_size": 12,
                "agreement_labels": 0,
                "train_loss": 0.1,
                "rollout_outcome": 1.0,
                "advance": "demos exhausted",
            }
        ]
        s.add(RunLoop(run_id=run_id, dagger_state={"history": history}, plan=None))
    return run_id


def test_a_run_is_created_from_the_form_with_the_keyboard_and_errors_beside_fields(
    page, server, data
):
    admin = data.person("admin")
    sign_in(page, server, admin)
    page.set_viewport_size(PHONE)
    page.goto(server.url("/admin/runs/new"))
    type_into(page, page.get_by_label("name", exact=True), "keyboard run")
    type_into(page, page.get_by_label("analytical demonstrations", exact=True), "4")
    type_into(
        page, page.get_by_label("crowd demonstrations", exact=True), "0"
    )  # refused: at least 1
    type_into(page, page.get_by_label("budget", exact=True), "3")
    page.keyboard.press("Enter")  # submits the form
    page.wait_for_url("**/admin/runs")
    error = page.locator("#e-tier_crowd_demos")
    assert "greater than or equal to 1" in error.inner_text()
    assert (
        page.get_by_label("crowd demonstrations", exact=True).get_attribute("aria-invalid")
        == "true"
    )
    assert page.get_by_label("name", exact=True).input_value() == "keyboard run"  # kept
    no_sideways_scroll(page)
    screenshot(page, "console-run-form-error", full_page=True)
    runs_before = len(server.api("GET", "/runs", admin).json())

    type_into(page, page.get_by_label("crowd demonstrations", exact=True), "2")
    press_on(page, page.get_by_role("button", name="Create the run"))
    page.wait_for_url("**/admin/runs/*?done=created")
    assert page.locator("#run-status").inner_text() == "pending"
    runs = server.api("GET", "/runs", admin).json()
    assert len(runs) == runs_before + 1
    made = runs[-1]
    assert made["name"] == "keyboard run" and made["budget"] == 3
    assert [(t["tier"], t["demos"]) for t in made["tiers"]] == [("analytical", 4), ("crowd", 2)]


def test_the_run_page_shows_its_progress_and_is_paused_budgeted_and_cancelled_by_keyboard(
    page, server, data
):
    admin, crowd = data.person("admin"), data.person("crowd")
    run_id = run_with_history(server, data)
    data.rollout(run_id, 12, "crowd", seed=3)
    label_through_the_api(server, crowd)
    sign_in(page, server, admin)
    page.goto(server.url(f"/admin/runs/{run_id}"))
    assert page.locator("#run-status").inner_text() == "waiting for labels"
    assert "demos exhausted" in page.locator("#rounds-table").inner_text()
    assert "scored 0.80 / 2" in page.locator("#timeline").inner_text()
    gifs = page.locator("#rollouts img")
    assert gifs.count() == 2
    for i in range(gifs.count()):
        gifs.nth(i).scroll_into_view_if_needed()
        page.wait_for_function(
            "img => img.complete && img.naturalWidth === 250", arg=gifs.nth(i).element_handle()
        )
    jsonl = page.locator("#dataset-jsonl").get_attribute("href")
    assert len(page.request.get(server.url(jsonl)).text().splitlines()) == 24
    # The LeRobot export is a link of the run's page too: a tar of a LeRobot v3.0 dataset.
    lerobot = page.request.get(server.url(page.locator("#dataset-lerobot").get_attribute("href")))
    assert lerobot.ok and lerobot.headers["content-type"] == "application/x-tar"
    with tarfile.open(fileobj=io.BytesIO(lerobot.body())) as tar:
        assert any(name.endswith("meta/info.json") for name in tar.getnames())
    timeline, plots = (
        page.locator("#timeline").bounding_box(),
        page.locator(".plots").bounding_box(),
    )
    assert timeline["y"] + timeline["height"] <= plots["y"], (timeline, plots)
    screenshot(page, "console-run", full_page=True)

    press_on(page, page.get_by_role("button", name="Pause"))
    page.wait_for_url("**done=paused")
    assert page.locator("#run-status").inner_text() == "paused"
    assert server.api("GET", f"/runs/{run_id}", admin).json()["status"] == "paused"
    type_into(page, page.get_by_label("Budget (cost units)"), "-2")
    page.keyboard.press("Enter")
    assert "greater than or equal to 0" in page.locator("#budget-error").inner_text()
    type_into(page, page.get_by_label("Budget (cost units)"), "0.5")
    page.keyboard.press("Enter")
    page.wait_for_url("**done=budget")
    assert server.api("GET", f"/runs/{run_id}", admin).json()["budget"] == 0.5
    press_on(page, page.get_by_role("button", name="Resume"))
    page.wait_for_url("**done=resumed")
    page.set_viewport_size(PHONE)
    no_sideways_scroll(page)
    screenshot(page, "console-run-phone")
    press_on(page, page.get_by_role("button", name="Cancel the run"))
    page.wait_for_url("**done=cancelled")
    assert page.locator("#run-status").inner_text() == "cancelled"
    assert page.get_by_role("button", name="Pause").count() == 0


def test_people_are_added_disabled_and_given_passwords_with_the_keyboard(page, server, data):
    admin = data.person("admin")
    sign_in(page, server, admin)
    page.set_viewport_size(PHONE)
    page.goto(server.url("/admin/people"))
    name = f"newcomer{uuid.uuid4().hex[:6]}"
    type_into(page, page.get_by_label("Username"), name)
    type_into(page, page.get_by_label("Password", exact=True), "short")
    page.keyboard.press("Enter")
    assert "password must be" in page.locator("#new-password-error").inner_text()
    assert page.get_by_label("Username").input_value() == name
    type_into(page, page.get_by_label("Password", exact=True), PASSWORD)
    page.get_by_label("Role").focus()
    page.keyboard.press("ArrowDown")  # crowd -> expert
    press_on(page, page.get_by_role("button", name="Add"))
    page.wait_for_url("**done=created**")
    row = page.locator(f'tr[data-username="{name}"]')
    assert row.locator("td").nth(1).inner_text() == "expert"
    no_sideways_scroll(page)

    press_on(page, row.get_by_role("button", name=f"Disable {name}"))
    page.wait_for_url("**done=disabled**")
    assert "disabled" in page.locator(f'tr[data-username="{name}"] .status').inner_text()
    users = {u["username"]: u for u in server.api("GET", "/users", admin).json()}
    assert users[name]["disabled"] is True
    row = page.locator(f'tr[data-username="{name}"]')
    press_on(page, row.get_by_role("button", name=f"Enable {name}"))
    page.wait_for_url("**done=enabled**")
    row = page.locator(f'tr[data-username="{name}"]')
    type_into(page, row.get_by_label(f"New password for {name}"), "another long password")
    page.keyboard.press("Enter")
    page.wait_for_url("**done=password**")
    assert server.token(name, "another long password")
    screenshot(page, "console-people-phone", full_page=True)
    page.set_viewport_size({"width": 1280, "height": 800})
    screenshot(page, "console-people")


def test_labels_are_reviewed_over_their_frames_and_a_rejected_one_leaves_the_dataset(
    page, server, data
):
    admin, crowd = data.person("admin"), data.person("crowd")
    run_id = data.run(name="review demo")
    data.rollout(run_id, 6, "crowd", seed=4)
    label_through_the_api(server, crowd)
    with server.db.session(write=False) as s:
        ids = [i for (i,) in s.query(Label.id).filter(Label.run_id == run_id).order_by(Label.id)]
    sign_in(page, server, admin)
    page.goto(server.url(f"/admin/review?run={run_id}"))
    items = page.locator(".review-item")
    assert items.count() == 6
    # The frame under the arm as drawn: the image loads inside the SVG.
    first = items.first
    assert first.locator("polygon").count() == 24  # the whole frame and the close-up
    target = page.locator(f'.review-item[data-label-id="{ids[2]}"]')
    assert "+5.7°" in target.locator("table.compare").inner_text()  # 0.1 rad, the label's
    screenshot(page, "console-review")
    press_on(page, target.get_by_role("button", name=f"Reject label {ids[2]}"))
    page.wait_for_url("**done=reviewed**")
    assert page.locator(f'.review-item[data-label-id="{ids[2]}"]').count() == 0  # unreviewed view
    page.goto(server.url(f"/admin/review?run={run_id}&show=rejected"))
    assert page.locator(".review-item").count() == 1
    assert page.locator(".decision-text").inner_text() == "rejected"
    page.set_viewport_size(PHONE)
    no_sideways_scroll(page)
    screenshot(page, "console-review-phone", full_page=True)
    exported = server.api("GET", f"/runs/{run_id}/dataset?format=jsonl", admin).text.splitlines()
    assert len(exported) == 5 and all(f'"label_id": {ids[2]},' not in line for line in exported)


def test_known_answers_and_the_earnings_export(page, server, data):
    from backend.db import known_answers as ka
    from backend.db.models import Person

    admin, crowd = data.person("admin"), data.person("crowd")
    frame_ids = data.known_answers()
    with server.db.session() as s:
        person = s.query(Person).filter(Person.username == crowd).one().id
        answers = ka.list_known_answers(s)
        ka.answer_in_tutorial(s, answers[0].id, person, list(answers[0].expert_control))
        ka.answer_in_tutorial(s, answers[1].id, person, [0.0, 0.0, 0.0, 0.0])
    sign_in(page, server, admin)
    page.goto(server.url("/admin/known-answers"))
    assert page.locator("#ka-list > li").count() >= len(frame_ids)
    row = page.locator(f'#quality-table tr[data-username="{crowd}"]')
    assert row.locator("td").last.inner_text() in ("1 of 2", "2 of 2")
    screenshot(page, "console-known-answers")
    page.set_viewport_size(PHONE)
    no_sideways_scroll(page)

    with page.expect_download() as info:
        press_on(page, page.get_by_role("link", name="Earnings (CSV)"))
    download = info.value
    assert download.suggested_filename == "earnings.csv"
    with open(download.path()) as f:
        rows = list(csv.DictReader(io.StringIO(f.read())))
    assert rows and set(rows[0]) >= {"username", "tier", "labels", "earned", "rejected_cost"}
