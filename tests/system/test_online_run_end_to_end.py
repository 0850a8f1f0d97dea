"""A whole online run, end to end, as deployed: a server, `ladder worker` processes and bots over
HTTP, on SQLite with one worker and on PostgreSQL with three, and with workers killed (-9) in the
middle of every kind of job.

The run: analytical (2 demos, labelled by the worker) -> crowd (2, crowd bots) -> expert (1, an
expert bot), two roll-outs a round, ε = 0 so each tier moves up when its demonstrations are used
up; a tiny policy network, a few training iterations, two test configurations per evaluation.
"""

from __future__ import annotations

import signal
from typing import Any

import pytest
from sqlalchemy import func, select

from backend.db.models import CostEntry, Evaluation, Frame, Label, PolicyVersion, Rollout
from backend.db.session import Database
from backend.sim.limits import T
from backend.supervisors.tiers import COST_PER_DEMO
from worker.local import LocalSystem

pytestmark = pytest.mark.slow

TIERS = [
    {"tier": "analytical", "demos": 2},
    {"tier": "crowd", "demos": 2},
    {"tier": "expert", "demos": 1},
]
RUN = {
    "name": "end to end",
    "tiers": TIERS,
    "strategy": "transfer_agree",
    "epsilon": 0.0,
    "rollouts_per_round": 2,
    "max_rounds_per_tier": 3,
    "seed": 3,
    "options": {  # training settings are fields; `options` is still accepted for them
        "min_iterations": 3,
        "max_iterations": 3,
        "batch_size": 32,
        "eval_configs": 2,
        "clutter": [0, 3],
    },
}
EVALUATED_VERSIONS = [0, 1, 2, 3]  # untrained, after analytical, after crowd, after expert


def start(system: LocalSystem, workers: int) -> tuple[Any, int]:
    system.prepare(bots={"crowd": 1, "expert": 1})
    system.start_server()
    admin = system.admin()
    response = admin.post("/api/v1/runs", json=RUN)
    assert response.status_code == 201, response.text
    for i in range(workers):
        system.start_worker(f"worker-{i + 1}")
    system.start_bots("crowd")
    system.start_bots("expert")
    return admin, response.json()["id"]


def run_status(admin: Any, run_id: int) -> dict[str, Any]:
    return admin.get(f"/api/v1/runs/{run_id}").json()


def wait_done(system: LocalSystem, admin: Any, run_id: int, timeout: float = 240.0) -> dict:
    def finished() -> dict | None:
        run = run_status(admin, run_id)
        assert run["status"] != "failed", run["error"]
        return run if run["status"] == "done" else None

    return system.wait_for(finished, timeout, f"run {run_id} to be done", every=0.5)


def check_completed_run(system: LocalSystem, admin: Any, run_id: int) -> None:
    """Every tier taught, every policy evaluated, costs = demos x cost, nothing twice."""
    run = run_status(admin, run_id)
    assert run["status"] == "done" and run["current_tier"] == "expert"

    costs = admin.get(f"/api/v1/runs/{run_id}/costs").json()
    for tier in TIERS:
        got = costs["by_tier"][tier["tier"]]
        assert got["demos"] == tier["demos"]
        assert got["labels"] == tier["demos"] * T
        assert got["cost"] == pytest.approx(tier["demos"] * COST_PER_DEMO[tier["tier"]])
    assert costs["total"] == pytest.approx(
        sum(t["demos"] * COST_PER_DEMO[t["tier"]] for t in TIERS)
    )

    scores = admin.get(f"/api/v1/runs/{run_id}/scores").json()
    assert [s["policy_version"] for s in scores] == EVALUATED_VERSIONS
    assert [s["tier"] for s in scores] == ["analytical", "analytical", "crowd", "expert"]
    cumulative = [s["cumulative_cost"] for s in scores]
    assert cumulative == pytest.approx([0.0, 0.02, 0.22, 1.22])
    assert all(0.0 <= s["score"] <= 2.0 and len(s["outcomes"]) == 2 for s in scores)

    rounds = admin.get(f"/api/v1/runs/{run_id}/rounds").json()
    assert rounds["finished"] and rounds["round_in_flight"] is None
    assert [(r["tier"], r["demos"], r["advance"]) for r in rounds["rounds"]] == [
        ("analytical", 2, "demos_exhausted"),
        ("crowd", 2, "demos_exhausted"),
        ("expert", 1, "demos_exhausted"),
    ]

    db = Database(system.database_url)
    try:
        with db.session(write=False) as s:
            demos = sum(t["demos"] for t in TIERS)
            rollouts = s.scalars(select(Rollout).where(Rollout.run_id == run_id)).all()
            assert len(rollouts) == demos
            assert all(r.status == "labelled" for r in rollouts)
            frames = s.scalar(
                select(func.count())
                .select_from(Frame)
                .join(Rollout, Rollout.id == Frame.rollout_id)
                .where(Rollout.run_id == run_id)
            )
            assert frames == demos * T
            labels = s.execute(
                select(Label.frame_id, Label.tier, Label.person_id).where(Label.run_id == run_id)
            ).all()
            assert len(labels) == demos * T
            assert len({(f, t) for f, t, _ in labels}) == demos * T  # no frame labelled twice
            by_tier = {
                t: [p for _, tier, p in labels if tier == t]
                for t in ("analytical", "crowd", "expert")
            }
            assert all(p is None for p in by_tier["analytical"])  # the worker's labels
            assert all(p is not None for p in by_tier["crowd"] + by_tier["expert"])  # bots'
            ledger = s.scalars(select(CostEntry).where(CostEntry.run_id == run_id)).all()
            assert len(ledger) == demos
            assert len({e.rollout_id for e in ledger}) == demos
            versions = s.scalars(
                select(PolicyVersion.version).where(PolicyVersion.run_id == run_id)
            ).all()
            assert sorted(versions) == EVALUATED_VERSIONS
            evaluations = s.scalar(
                select(func.count()).select_from(Evaluation).where(Evaluation.run_id == run_id)
            )
            assert evaluations == len(versions)
    finally:
        db.dispose()

    jobs = admin.get("/api/v1/jobs", params={"run_id": run_id}).json()
    assert {j["status"] for j in jobs} == {"done"}
    assert admin.get("/api/v1/jobs", params={"status": "dead"}).json() == []


def test_an_online_run_on_sqlite_with_one_worker_and_bots_runs_to_done(system: LocalSystem):
    admin, run_id = start(system, workers=1)
    wait_done(system, admin, run_id)
    check_completed_run(system, admin, run_id)
    # The bots see no work left and leave; the worker stops cleanly on SIGTERM.
    system.wait_for(
        lambda: all(system.processes[f"{t}-bots"].poll() == 0 for t in ("crowd", "expert")),
        30,
        "the bots to exit",
    )
    assert system.stop("worker-1") == 0


KINDS = ("start_run", "evaluate", "plan_round", "rollout", "label", "train")


def _job_held(admin: Any, run_id: int, kind: str, pid: int) -> bool:
    jobs = admin.get("/api/v1/jobs", params={"run_id": run_id, "status": "running"}).json()
    return any(j["kind"] == kind and f":{pid}:" in (j["lease_owner"] or "") for j in jobs)


@pytest.mark.postgres
@pytest.mark.parametrize("database_url", ["postgres"], indirect=True)
def test_on_postgres_workers_killed_in_every_kind_of_job_then_three_finish_the_run(
    system: LocalSystem,
):
    """One victim worker at a time holds a job of each kind just before committing it and is
    killed with SIGKILL; the next worker retries the job after its lease runs out. Then three
    workers share the rest of the run. Nothing is stored, labelled, charged or trained twice."""
    admin, run_id = start(system, workers=0)
    # The next victim starts while the current one holds its job (which nobody else can take
    # before its lease runs out), so process start-ups overlap the waits.
    victim = system.start_worker(f"victim-{KINDS[0]}", LADDER_WORKER_HOLD=f"{KINDS[0]}=120")
    for i, kind in enumerate(KINDS):
        system.wait_for(
            lambda kind=kind, pid=victim.pid: _job_held(admin, run_id, kind, pid),
            120,
            f"the victim to hold a {kind} job",
        )
        current = victim
        if i + 1 < len(KINDS):
            victim = system.start_worker(
                f"victim-{KINDS[i + 1]}", LADDER_WORKER_HOLD=f"{KINDS[i + 1]}=120"
            )
        current.send_signal(signal.SIGKILL)
        current.wait()
    for i in range(3):
        system.start_worker(f"worker-{i + 1}")
    wait_done(system, admin, run_id)
    check_completed_run(system, admin, run_id)
    retried = [
        j for j in admin.get("/api/v1/jobs", params={"run_id": run_id}).json() if j["attempts"] > 1
    ]
    assert {j["kind"] for j in retried} == set(KINDS)
    worked = [n for n in ("worker-1", "worker-2", "worker-3") if "done in" in system.log_tail(n)]
    assert len(worked) >= 2, "the three workers did not share the jobs"
