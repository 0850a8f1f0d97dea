"""The admin dashboard in Chromium: runs, costs by tier, labels per person, the score-against-cost
plot, live refresh without reloading, and names shown as text."""

from __future__ import annotations

import json

import pytest
from browser_helpers import screenshot, sign_in, simulated_frames

from backend.db.labelling import record_programmatic_labels
from backend.db.policies import add_evaluation, add_policy_version, policy_store
from backend.db.rollouts import create_rollout

pytestmark = pytest.mark.browser


def label_through_the_api(server, username: str) -> None:
    """A person takes an assignment and submits the policy's own controls, by REST."""
    r = server.api("POST", "/assignments", username)
    assert r.status_code == 201, r.text
    a = r.json()
    labels = [{"frame_id": f["frame_id"], "control": f["policy_control"]} for f in a["frames"]]
    path = f"/assignments/{a['assignment_id']}/labels"
    assert server.api("POST", path, username, json={"labels": labels}).status_code == 201


def evaluate(server, run_id: int, tier: str, outcomes: list[int]) -> None:
    with server.db.session() as s:
        store = policy_store(server.settings.policies_dir)
        version = add_policy_version(s, run_id, tier, 1, b"weights", store).version
        add_evaluation(s, run_id, version, outcomes)


def analytical_labels(server, run_id: int, seed: int) -> None:
    frames = simulated_frames(10, seed)
    with server.db.session() as s:
        rollout = create_rollout(s, run_id, 0, None, frames, server.store, tier="analytical")
        controls = [f.policy_control for f in frames]
        record_programmatic_labels(s, run_id, rollout.id, "analytical", controls, f"t:{rollout.id}")


def test_the_dashboard_shows_costs_and_plots_and_refreshes_itself(page, server, data):
    admin, crowd = data.person("admin"), data.person("crowd")
    name = "<img src=x onerror=alert(1)> demo $x$"
    run_id = data.run(name=name)
    analytical_labels(server, run_id, seed=1)
    evaluate(server, run_id, "analytical", [0, 1, 0, 2])
    data.rollout(run_id, 10, "crowd", seed=2)
    label_through_the_api(server, crowd)
    evaluate(server, run_id, "crowd", [1, 2, 2, 2])

    sign_in(page, server, admin)
    assert page.url.endswith("/admin")
    row = page.locator(f'#runs-body tr[data-run-id="{run_id}"]')
    row.wait_for()
    cells = row.locator("td").all_inner_texts()
    costs = server.api("GET", f"/runs/{run_id}/costs", admin).json()
    assert cells[0] == f"{name} (#{run_id})"  # the markup in the name is text
    assert cells[1] == "waiting for labels" and cells[2] == "crowd" and cells[3] == "1"
    assert cells[5] == f"{costs['total']:.3f}"
    assert cells[6] == "1.75 / 2"
    # The tier rows total every run on the server (other tests' too): as the overview says,
    # and this run's labels among them.
    tier_rows = page.locator("#tiers-body tr").all_inner_texts()
    tiers = {r.split("\t")[0]: r.split("\t")[1:] for r in tier_rows}
    overview = server.api("GET", "/admin/overview", admin).json()["by_tier"]
    for total in overview:
        assert tiers[total["tier"]][:2] == [str(total["labels"]), str(total["demos"])]
    totals = {total["tier"]: total for total in overview}
    assert totals["analytical"]["labels"] >= 10 and totals["crowd"]["labels"] >= 10
    # Its labels download from the row, through the same API (the session cookie signs in).
    jsonl = row.get_by_role("link", name="JSON lines").get_attribute("href")
    exported = [
        json.loads(line) for line in page.request.get(server.url(jsonl)).text().splitlines()
    ]
    assert len(exported) == 20 and {r["tier"] for r in exported} == {"crowd", "analytical"}
    people = page.locator("#people-body tr", has_text=crowd).inner_text().split("\t")
    assert people[:4] == [crowd, "crowd", "10", "1"]

    # The score-against-cost plot and the others are real images, drawn by the server.
    plot = page.locator(f'#run-plots figure[data-run-id="{run_id}"] img')
    plot.wait_for()
    images = [plot, page.locator("#cost-over-time"), page.locator("#labels-by-tier")]
    for img in images:
        r = page.request.get(server.url(img.get_attribute("src")))
        assert r.status == 200 and r.headers["content-type"].startswith("image/svg+xml")
        assert b"<svg" in r.body()
    for img in images:
        img.evaluate("i => i.decode()")
        assert img.evaluate("i => i.complete && i.naturalWidth > 0")
    screenshot(page, "admin-dashboard", full_page=True)
    page.set_viewport_size({"width": 768, "height": 1024})
    screenshot(page, "admin-tablet", full_page=True)
    page.set_viewport_size({"width": 1280, "height": 800})

    # Live: new charges and a new evaluation appear without a reload.
    page.evaluate("window.__stillTheSamePage = true")
    before_src = plot.get_attribute("src")
    analytical_labels(server, run_id, seed=3)
    evaluate(server, run_id, "crowd", [2, 2, 2, 2])
    new_total = server.api("GET", f"/runs/{run_id}/costs", admin).json()["total"]
    best = f'#runs-body tr[data-run-id="{run_id}"] td:nth-child(7):text-is("2.00 / 2")'
    page.wait_for_selector(best)
    assert row.locator("td").nth(5).inner_text() == f"{new_total:.3f}"
    page.wait_for_selector(
        f'#run-plots figure[data-run-id="{run_id}"] img:not([src="{before_src}"])'
    )
    assert page.evaluate("window.__stillTheSamePage") is True
