"""Fault drills with small counts (benchmarks/faults.py runs the full ones): kill -9 the server
during submissions, kill -9 workers at random moments, restart PostgreSQL mid-run, fill the data
folder while frames are stored; after each, nothing lost, nothing twice, the run finished."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "faults.py"
_spec = importlib.util.spec_from_file_location("ladder_fault_drills", _PATH)
faults = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = faults  # dataclasses look their module up there
_spec.loader.exec_module(faults)


def drill(run, *args, **kwargs) -> dict:
    try:
        return run(*args, **kwargs)
    except faults.Skip as exc:
        pytest.skip(str(exc))


@pytest.mark.postgres
@pytest.mark.timeout(600)
def test_the_server_killed_during_submissions_loses_nothing_and_charges_nothing_twice(tmp_path):
    out = drill(faults.drill_server_kills, 2, clients=4, folder=tmp_path)
    assert out["server kills"] == 2
    assert out["submissions acknowledged"] >= 30
    # Bodies the server stored from a try the client had given up on, answered 200 on the retry.
    assert out["bodies answered 200 (stored by an earlier try, replayed)"] >= 1


@pytest.mark.postgres
@pytest.mark.timeout(600)
def test_workers_killed_at_random_moments_leave_every_run_done_with_each_effect_once(tmp_path):
    # One round of two roll-outs: 9 jobs (start, evaluate, plan, 2 roll-outs, 2 labels, train,
    # evaluate), 4 of them killed once or twice.
    # The drill itself checks the run done, no job dead, each label and charge once. Which kinds
    # are running when a kill comes depends on the machine's speed (on idle cores: evaluate and
    # roll-out jobs only), so the kinds killed are not asserted here.
    out = drill(faults.drill_worker_kills, 4, runs=1, folder=tmp_path, demos=2)
    assert out["worker kills"] == 4
    assert sum(out["kills by job kind"].values()) == 4


@pytest.mark.timeout(600)
def test_a_postgres_restart_in_the_middle_of_a_run_and_the_run_still_finishes(tmp_path):
    out = drill(faults.drill_postgres_restarts, 1, folder=tmp_path)
    assert out["run done"] == 1


@pytest.mark.timeout(600)
def test_a_full_data_folder_says_storage_full_and_loses_nothing_acknowledged(tmp_path):
    out = drill(faults.drill_full_disk, folder=tmp_path, full_seconds=12.0)
    assert out["/health answers while full"].get("storage full", 0) >= 1
    assert out["run done"] == 1


_COUNT_ON_A_FULL_FOLDER = """
import os, sys
from pathlib import Path
from backend import metrics
folder = Path(sys.argv[1])
metrics.enable(folder / "metrics")
metrics.http_request("GET", "/first", 200, 0.01)
fd = os.open(folder / "filler", os.O_WRONLY | os.O_CREAT)
try:
    while True:
        os.write(fd, bytes(4096))
except OSError:
    os.close(fd)
for i in range(2000):  # new series: the metric files must grow
    metrics.http_request("GET", f"/route-{i}-" + "x" * 40, 200, 0.01)
    metrics.job_finished("rollout", "failed", 0.5)
print("still counting")
"""


@pytest.mark.timeout(120)
def test_counting_metrics_on_a_full_data_folder_drops_counts_instead_of_killing_the_process(
    tmp_path,
):
    """prometheus-client maps sparse files: on a full disk the first write to a new page was a
    SIGBUS (the worker died silently in the full-disk drill)."""
    try:
        small = faults.small_folder(tmp_path / "small", 1)
        folder = small.__enter__()
    except faults.Skip as exc:
        pytest.skip(str(exc))
    try:
        result = subprocess.run(
            [sys.executable, "-c", _COUNT_ON_A_FULL_FOLDER, str(folder)],
            capture_output=True,
            text=True,
            timeout=100,
        )
    finally:
        small.__exit__(None, None, None)
    assert result.returncode == 0, (result.returncode, result.stderr[-2000:])
    assert "still counting" in result.stdout
    assert "metrics not recorded" in result.stderr
