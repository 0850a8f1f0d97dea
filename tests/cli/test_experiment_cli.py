"""`ladder experiment paper` as a researcher runs it: the smoke preset end to end, its files,
a stop and a resume that runs no finished round again, one-line errors, and Ray's local mode."""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import time
from pathlib import Path

import pytest

from backend.experiments.conditions import CONDITION_NAMES

ROOT = Path(__file__).resolve().parents[2]
LADDER = ROOT / ".venv" / "bin" / "ladder"
CONDITION_KEYS = {
    "name",
    "tiers",
    "strategy",
    "seeds",
    "scores",
    "score_mean",
    "score_ci95",
    "cost_mean",
    "curve",
}
PLOTS = ["scores_vs_cost", "scores", "cost_to_reach"]


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def paper(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    """`ladder experiment paper ARGS`; past the timeout its whole process group is killed (the
    roll-out pool's workers with it), then TimeoutExpired is raised."""
    command = [str(LADDER), "experiment", "paper", "--quiet", *args]
    process = subprocess.Popen(
        command,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = process.communicate(timeout=timeout)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.communicate()
    return subprocess.CompletedProcess(command, process.returncode, out, err)


@pytest.mark.slow
@pytest.mark.timeout(1800)  # shared cores: the subprocesses' own limits come first
def test_the_smoke_preset_runs_every_condition_and_writes_results_tables_and_plots(tmp_path):
    out = tmp_path / "smoke"
    started, cpu = time.perf_counter(), _children_cpu()
    result = paper("--preset", "smoke", "--jobs", "2", "--out", str(out))
    assert result.returncode == 0, result.stderr
    # The budget is 3 minutes on 2 free cores; on shared cores the CPU time says more.
    print(f"smoke preset: {time.perf_counter() - started:.0f} s, {_children_cpu() - cpu:.0f} CPU s")

    results = json.loads((out / "results.json").read_text())
    assert {"preset", "command", "machine", "conditions"} <= set(results)
    assert results["preset"] == "smoke" and results["complete"] is True
    assert results["command"].startswith("ladder experiment paper --preset smoke")
    assert results["machine"]["cpu"] and results["machine"]["cores"] >= 1
    assert isinstance(results["machine"]["cpu_flags"], list)
    assert "SIMULATION" in results["label"]
    assert [c["name"] for c in results["conditions"]] == list(CONDITION_NAMES)
    by_name = {c["name"]: c for c in results["conditions"]}
    for c in results["conditions"]:
        assert set(c) >= CONDITION_KEYS, c["name"]
        assert len(c["seeds"]) == len(c["scores"]) == 1
        lo, hi = c["score_ci95"]
        assert 0 <= lo <= c["score_mean"] <= hi <= 2
        assert c["curve"] and c["curve"][-1]["cost"] == pytest.approx(c["cost_mean"])
        costs = [p["cost"] for p in c["curve"]]
        assert costs == sorted(costs)  # cumulative
        for point in c["curve"]:
            assert {"cost", "score_mean", "score_ci95"} <= set(point)
    # Costs are the tiers' own: 2 analytical demos at 0.01 each, and so on.
    assert by_name["analytical_only"]["cost_mean"] == pytest.approx(0.02)
    assert by_name["expert_only"]["cost_mean"] == pytest.approx(2.0)
    assert by_name["hierarchy_analytical_expert"]["cost_mean"] == pytest.approx(1.01)
    assert [t["tier"] for t in by_name["three_tier"]["tiers"]] == [
        "analytical",
        "sim_crowd",
        "sim_expert",
    ]
    assert by_name["strategy_aggregate"]["strategy"] == "aggregate"
    assert by_name["expert_only"]["strategy"] is None  # one tier switches nothing
    # Labels per state: charged what each state bought, the overlap roll-out at every price.
    for name in ("gated", "routed", "routed_gated"):
        (record,) = [
            json.loads(p.read_text())["record"]
            for p in (out / "runs" / name / "seed-0").glob("round-*.json")
        ]
        assert record["routing"]["visited"] == 2 * 100
        assert record["bought"]["sim_expert"] > 0
        assert 0 < by_name[name]["cost_mean"] == pytest.approx(record["cumulative_cost"])
        # results.json says where the labels and the money went (one seed: that round's own)
        per_state = by_name[name]["per_state"]
        assert per_state["visited"] == 200
        assert per_state["labelled"] == record["routing"]["labelled"]
        assert per_state["bought"] == record["bought"]
        assert sum(per_state["cost_by_tier"].values()) == pytest.approx(record["cumulative_cost"])
    assert "per_state" not in by_name["expert_only"]
    assert set(by_name["routed"]["per_state"]["pairs"]) == {
        "analytical->sim_crowd",
        "sim_crowd->sim_expert",
    }
    routed = json.loads((out / "runs" / "routed" / "seed-0" / "round-1.json").read_text())
    assert set(routed["record"]["bought"]) == {"analytical", "sim_crowd", "sim_expert"}
    assert routed["record"]["bought"]["analytical"] >= 100  # the overlap roll-out
    reach = {r["name"]: r for r in results["cost_to_reach_expert_only"]}
    assert set(reach) == set(CONDITION_NAMES) - {"expert_only"}
    for r in reach.values():
        assert {"cost", "ratio", "ratio_ci95"} <= set(r)

    table = (out / "results.md").read_text()
    assert "SIMULATION" in table and "hierarchy_analytical_expert" in table
    assert "Cost to reach expert-only's score" in table
    assert "## Labels per state" in table and "| routed_gated |" in table
    for stem in PLOTS:
        assert (out / f"{stem}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert "<svg" in (out / f"{stem}.svg").read_text()

    # Run again: everything is done, nothing runs, the same numbers come out.
    again = paper("--preset", "smoke", "--jobs", "2", "--out", str(out), timeout=120)
    assert again.returncode == 0, again.stderr
    n = len(CONDITION_NAMES)
    assert f"resuming: {n} of {n}" in again.stderr
    assert json.loads((out / "results.json").read_text())["conditions"] == results["conditions"]


@pytest.mark.slow
@pytest.mark.timeout(1800)  # shared cores: the subprocesses' own limits come first
def test_a_stopped_experiment_resumes_without_running_a_finished_round_again(tmp_path):
    out = tmp_path / "stopped"
    name = "hierarchy_analytical_crowd"  # two rounds, the cheapest to run
    args = ["--preset", "smoke", "--conditions", name, "--jobs", "1", "--out", str(out)]
    seed = out / "runs" / name / "seed-0"
    process = subprocess.Popen(
        [str(LADDER), "experiment", "paper", "--quiet", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group: Ctrl-C reaches the workers too
    )
    try:
        deadline = time.monotonic() + 900
        while not (seed / "checkpoint" / "state.json").is_file():
            assert process.poll() is None, process.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.2)
        first = (seed / "round-1.json").read_text()
        os.killpg(process.pid, signal.SIGINT)  # what Ctrl-C in a terminal sends
        _, err = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    assert process.returncode == 130, err
    assert "the same command resumes" in err
    assert not (seed / "done.json").exists()

    result = paper(*args)
    assert result.returncode == 0, result.stderr
    assert (seed / "round-1.json").read_text() == first  # round 1 was not run again
    done = json.loads((seed / "done.json").read_text())
    assert [r["round"] for r in done["rounds"]] == [1, 2]
    assert not (seed / "checkpoint").exists()
    (entry,) = json.loads((out / "results.json").read_text())["conditions"]
    assert entry["name"] == name and len(entry["curve"]) == 2


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--preset", "smoke", "--seeds", "0"], "--seeds must be at least 1"),
        (["--preset", "smoke", "--jobs", "0"], "--jobs must be at least 1"),
        (["--preset", "smoke", "--conditions", "bogus"], "unknown condition 'bogus'"),
    ],
)
def test_bad_settings_are_one_line_and_exit_2_before_any_work(tmp_path, args, message):
    out = tmp_path / "bad"
    result = paper(*args, "--out", str(out), timeout=60)
    assert result.returncode == 2
    assert message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not (out / "runs").exists()


def test_a_folder_of_another_presets_runs_is_refused(tmp_path):
    out = tmp_path / "mixed"
    first = paper("--preset", "smoke", "--report", "--out", str(out), timeout=60)
    assert first.returncode == 0, first.stderr  # nothing run: an empty report
    spec = out / "runs" / "expert_only" / "seed-0" / "spec.json"
    spec.parent.mkdir(parents=True)
    from backend.experiments.conditions import condition, preset, run_spec

    spec.write_text(
        json.dumps(run_spec(condition("expert_only"), preset("quick"), 0).model_dump(mode="json"))
    )
    result = paper("--preset", "smoke", "--out", str(out), timeout=60)
    assert result.returncode == 2
    assert "other settings than this preset's" in result.stderr
    assert not (spec.parent / "round-1.json").exists()


@pytest.mark.slow
@pytest.mark.timeout(1800)  # shared cores: the subprocesses' own limits come first
def test_ray_local_mode_runs_the_same_tasks_into_the_same_files(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    args = ["--preset", "smoke", "--conditions", "analytical_only", "hierarchy_analytical_crowd"]
    result = paper(*args, "--ray", "local", "--out", str(out))
    assert result.returncode == 0, result.stderr
    results = json.loads((out / "results.json").read_text())
    assert [c["name"] for c in results["conditions"]] == [
        "analytical_only",
        "hierarchy_analytical_crowd",
    ]
    assert "--ray local" in results["command"]
    # The same seeds on local processes give the same scores: one code path.
    local = paper(*args, "--jobs", "1", "--out", str(tmp_path / "local"))
    assert local.returncode == 0, local.stderr
    again = json.loads((tmp_path / "local" / "results.json").read_text())
    assert [c["scores"] for c in again["conditions"]] == [
        c["scores"] for c in results["conditions"]
    ]
