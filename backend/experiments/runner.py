"""Runs the paper's conditions: each (condition, seed) is one task, on local processes or Ray.

A task is `run_seed(task)`: one hierarchical-DAgger run (backend.learning.dagger.run_offline,
the loop the worker drives), its policy scored on the test set after every round. As each round
finishes the task writes, under DIR/runs/CONDITION/seed-I/,

    round-K.json     the round's record, the test-set outcomes and score, its seconds
    checkpoint/      the loop's state, policy and dataset after the last finished round
    done.json        once the run is over: every round, the spec, the machine it ran on

so a stopped experiment resumes where it stood: a finished seed is not run again, and an
unfinished one restarts from its last finished round (run_offline(state=...), the same rounds an
unstopped run would run). The checkpoint is deleted once the seed is done.

The tasks go to a pool: `LocalPool` (spawned processes, one torch thread each, so J processes
use J cores) or `RayPool` (each task a Ray task of one CPU). The driver code is the same for both
(`run_tasks`): submit, wait, gather, and write what a task returns, which holds everything the
files hold, so a Ray cluster without a shared file system still fills DIR (only the resumption
of a half-finished seed needs DIR visible to the cluster's nodes).
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import platform
import shutil
import socket
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from backend.experiments.conditions import (
    CONDITIONS,
    Preset,
    condition,
    planned_rounds,
    run_spec,
)
from backend.learning.spec import RunSpec

# --- the machine ----------------------------------------------------------------------------------


def machine() -> dict[str, Any]:
    """What this process runs on: CPU model and flags, cores, torch and its CPU fast path."""
    import torch

    model, flags = platform.processor() or platform.machine(), []
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as info:  # not Linux: no flags
        for line in info:
            key, _, value = line.partition(":")
            if key.strip() == "model name" and model in ("", platform.machine()):
                model = value.strip()
            elif key.strip() in ("flags", "Features") and not flags:
                flags = value.split()
    return {
        "host": socket.gethostname(),
        "cpu": model,
        "cpu_flags": flags,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
    }


# --- one (condition, seed) ------------------------------------------------------------------


def seed_dir(out: Path, name: str, seed_index: int) -> Path:
    return out / "runs" / name / f"seed-{seed_index}"


def _write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    tmp.replace(path)  # a reader (or a resumed run) never sees half a file


def _read_json(path: Path) -> Any:
    return json.loads(path.read_text())


def check_spec(where: Path, spec: RunSpec) -> None:
    """Refuse to mix runs of other settings into a seed's folder (a changed preset, say)."""
    path = where / "spec.json"
    if path.is_file():
        if RunSpec.model_validate(_read_json(path)) != spec:
            raise ValueError(
                f"{where} holds a run with other settings than this preset's; "
                "use another --out (or delete that folder)"
            )
    else:
        _write_json(path, spec.model_dump(mode="json"))


def _resume_point(where: Path) -> tuple[dict | None, list[dict]]:
    """The saved loop state (None: start afresh) and the round results it covers."""
    checkpoint = where / "checkpoint"
    if not (checkpoint / "state.json").is_file():
        checkpoint = where / "checkpoint.old"  # stopped while the checkpoint was replaced
    state_path = checkpoint / "state.json"
    if not state_path.is_file():
        return None, []
    state = _read_json(state_path)
    done_rounds = state["global_round"]
    rounds = []
    for k in range(1, done_rounds + 1):
        path = where / f"round-{k}.json"
        if not path.is_file():  # written before the checkpoint: absent only if tampered with
            return None, []
        rounds.append(_read_json(path))
    return state, rounds


def run_seed(task: dict[str, Any]) -> dict[str, Any]:
    """Run one (condition, seed) to its end, resuming from its folder; its full result."""
    import torch

    from backend.learning.dagger import run_offline
    from backend.learning.dataset import LabelledDataset
    from backend.learning.evaluation import evaluate
    from backend.learning.policy import Policy, PolicyController
    from backend.sim.scenes import TEST_SET

    torch.set_num_threads(1)  # one process per core: two threads each collapse on shared cores
    spec = RunSpec.model_validate(task["spec"])
    where = Path(task["dir"])
    where.mkdir(parents=True, exist_ok=True)
    check_spec(where, spec)
    # The test set is used for reporting only: nothing here chooses a setting by it.
    configs = TEST_SET[: spec.eval_configs]
    state, rounds = _resume_point(where)
    policy = dataset = saved = None
    if state is not None:
        saved = where / ("checkpoint" if (where / "checkpoint").is_dir() else "checkpoint.old")
        policy = Policy.load(saved / "policy.pt")
        dataset = LabelledDataset.load(saved / "dataset.npz")
    started = time.perf_counter()
    round_started = [started]
    seconds_before = sum(r["seconds"] for r in rounds)

    def on_round(loop, record) -> None:
        result = evaluate(PolicyController(loop.policy), configs, processes=1)
        now = time.perf_counter()
        entry = {
            "round": record.global_round,
            "record": record.to_dict(),
            "outcomes": result.outcomes,
            "score": result.score,
            "seconds": now - round_started[0],  # roll-outs, labels, training and scoring
        }
        round_started[0] = now
        _write_json(where / f"round-{record.global_round}.json", entry)
        # Then the checkpoint, replaced whole: a stop between the two reruns this round only.
        tmp = where / "checkpoint.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        loop.policy.save(tmp / "policy.pt", version=loop.policy_version)
        loop.dataset.save(tmp / "dataset.npz")
        for part in (loop.router, loop.risk):  # per-state runs' samples
            if part is not None:
                part.save(tmp)
        _write_json(tmp / "state.json", loop.state_dict())
        # The previous one is kept until the new one is in place (_resume_point reads either).
        old = where / "checkpoint.old"
        shutil.rmtree(old, ignore_errors=True)
        if (where / "checkpoint").is_dir():
            (where / "checkpoint").replace(old)
        tmp.replace(where / "checkpoint")
        shutil.rmtree(old, ignore_errors=True)
        rounds.append(entry)

    run_offline(
        spec,
        policy=policy,
        dataset=dataset,
        state=state,
        routing_sample=saved,
        progress=False,
        processes=1,
        on_round=on_round,
    )
    result = {
        "condition": task["condition"],
        "seed_index": task["seed_index"],
        "seed": spec.seed,
        "spec": spec.model_dump(mode="json"),
        "rounds": rounds,
        "score": rounds[-1]["score"],
        "outcomes": rounds[-1]["outcomes"],
        "cost": rounds[-1]["record"]["cumulative_cost"],
        "seconds": seconds_before + time.perf_counter() - started,
        "machine": machine(),
    }
    _write_json(where / "done.json", result)
    for saved in ("checkpoint", "checkpoint.old"):
        shutil.rmtree(where / saved, ignore_errors=True)
    return result


def store_result(out: Path, result: dict[str, Any]) -> None:
    """Write a returned result into DIR (a no-op where the task wrote it itself, locally)."""
    where = seed_dir(out, result["condition"], result["seed_index"])
    if (where / "done.json").is_file():
        return
    for entry in result["rounds"]:
        _write_json(where / f"round-{entry['round']}.json", entry)
    _write_json(where / "spec.json", result["spec"])
    _write_json(where / "done.json", result)


def finished(out: Path) -> list[dict[str, Any]]:
    """Every finished (condition, seed) in DIR."""
    return [_read_json(p) for p in sorted((out / "runs").glob("*/seed-*/done.json"))]


# --- the tasks of an experiment ---------------------------------------------------------------


def tasks_for(
    p: Preset, seeds: int, out: Path, names: Iterable[str] | None = None
) -> list[dict[str, Any]]:
    """Every (condition, seed) of the preset, seed-major (a stopped run has whole seeds)."""
    chosen = [condition(n) for n in names] if names else list(CONDITIONS)
    tasks = []
    for i in range(seeds):
        for c in chosen:
            spec = run_spec(c, p, i)
            where = seed_dir(out, c.name, i)
            if where.is_dir():
                check_spec(where, spec)  # before any work: a clear error, nothing changed
            tasks.append(
                {
                    "condition": c.name,
                    "seed_index": i,
                    "spec": spec.model_dump(mode="json"),
                    "dir": str(where),
                    "rounds": planned_rounds(spec),
                }
            )
    return tasks


# --- pools: local processes or Ray, behind one interface ----------------------------------------


def _init_local() -> None:
    import signal

    import torch

    torch.set_num_threads(1)
    # A stop is the driver's to handle: it terminates the pool. (Ctrl-C reaches the whole
    # process group; a worker dying of it first would only muddle the driver's stop.)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class LocalPool:
    """Spawned processes (safe with torch; the caller's main module needs a __main__ guard)."""

    def __init__(self, jobs: int) -> None:
        context = multiprocessing.get_context("spawn")
        self._pool = context.Pool(jobs, initializer=_init_local)

    def submit(self, task: dict[str, Any]) -> Any:
        return self._pool.apply_async(run_seed, (task,))

    def wait(self, handles: list, timeout: float) -> tuple[list, list]:
        deadline = time.monotonic() + timeout
        while True:
            done = [h for h in handles if h.ready()]
            if done or time.monotonic() >= deadline:
                return done, [h for h in handles if h not in done]
            time.sleep(0.2)

    def result(self, handle: Any) -> dict[str, Any]:
        return handle.get()

    def close(self, cancel: bool = False) -> None:
        if cancel:
            self._pool.terminate()  # a stop: the workers' unfinished rounds are rerun later
        else:
            self._pool.close()
        self._pool.join()


class RayPool:
    """Each task a Ray task of one CPU on the cluster at `address` ("local": a local instance)."""

    def __init__(self, address: str) -> None:
        try:
            import ray
        except ImportError:
            raise ValueError(
                "--ray needs Ray: pip install 'ladder[cluster]' (or pip install ray)"
            ) from None
        self._ray = ray
        if not ray.is_initialized():
            # Every node needs this package installed (pip install 'ladder[cluster]').
            kwargs: dict[str, Any] = {
                "runtime_env": {"env_vars": {"OMP_NUM_THREADS": "1"}},
                "log_to_driver": True,
            }
            if address != "local":
                kwargs["address"] = address
            ray.init(**kwargs)
        self._remote = ray.remote(num_cpus=1, max_retries=1)(run_seed)

    def submit(self, task: dict[str, Any]) -> Any:
        return self._remote.remote(task)

    def wait(self, handles: list, timeout: float) -> tuple[list, list]:
        return self._ray.wait(handles, num_returns=1, timeout=timeout)

    def result(self, handle: Any) -> dict[str, Any]:
        return self._ray.get(handle)

    def close(self, cancel: bool = False) -> None:
        self._ray.shutdown()


# --- the driver ----------------------------------------------------------------------------------


def rounds_done(task: dict[str, Any]) -> int:
    where = Path(task["dir"])
    if (where / "done.json").is_file():
        return task["rounds"]
    return len(list(where.glob("round-*.json")))


def run_tasks(
    tasks: list[dict[str, Any]],
    pool,
    out: Path,
    *,
    progress: bool = True,
    say: Callable[[str], None] = lambda line: print(line, file=sys.stderr, flush=True),
) -> list[dict[str, Any]]:
    """Run the tasks not yet done on `pool`, showing rounds done of all; their results."""
    from tqdm import tqdm

    todo = [t for t in tasks if not (Path(t["dir"]) / "done.json").is_file()]
    total = sum(t["rounds"] for t in tasks)
    bar = tqdm(
        total=total,
        initial=sum(rounds_done(t) for t in tasks),
        desc="rounds",
        unit="round",
        file=sys.stderr,
        disable=not progress,
        dynamic_ncols=True,
    )
    if len(todo) < len(tasks):
        say(f"resuming: {len(tasks) - len(todo)} of {len(tasks)} (condition, seed) runs done")
    handles = {}
    results = []
    try:
        handles = {pool.submit(t): t for t in todo}
        pending = list(handles)
        while pending:
            done, pending = pool.wait(pending, timeout=5.0)
            for handle in done:
                result = pool.result(handle)  # a task's error stops the run here, loudly
                store_result(out, result)
                results.append(result)
                task = handles[handle]
                say(
                    f"{task['condition']} seed {task['seed_index']}: score "
                    f"{result['score']:.2f} at cost {result['cost']:.3g} "
                    f"({result['seconds']:.0f} s)"
                )
            bar.n = sum(rounds_done(t) for t in tasks)
            bar.refresh()
    except BaseException:
        pool.close(cancel=True)
        bar.close()
        raise
    pool.close()
    bar.close()
    return results
