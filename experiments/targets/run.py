"""Issue 10's learning targets on the test set — SIMULATION results (simulated tiers only).

Conditions (each a RunSpec run by backend.learning.dagger.run_offline, the same loop the worker
drives; the network and training settings are RunSpec's defaults unless a condition says):

- `bc_sim_expert_20`: behaviour cloning, 20 sim_expert demonstrations (one round at β = 1),
  one keypoint network; `bc_sim_expert_20_median3`: the same with the median of 3.
- `dagger_sim_expert_20`: DAgger from sim_expert with the same 20 labelled roll-outs: a first
  round of demonstrations, then rounds of the policy's own roll-outs labelled by sim_expert
  (β 0.5: each step of those roll-outs executes the expert's control with probability 0.5, the
  best setting of the DAgger-defaults study on the validation set).
- `analytical_only`: DAgger from the analytical tier alone (compare: the tier's own test score).
- `bc_sim_expert_20_paper`: the paper's network on the BC data (portable path, fixed batches).

    run.py [--seeds 3] [--only NAME ...] [--jobs 2]   # resumes: finished seeds are kept
    run.py --report                                     # results.md from results.json
    run.py --study dagger-defaults [--seeds 2]          # DAgger settings, on the validation set

The DAgger-defaults study compares, at the same 20 sim_expert roll-outs, roll-outs per round,
β after the first round, and warm start against retraining each round, scored on the validation
configurations (training shapes) so that the choice never sees the test set.

Each (condition, seed) is saved to results-TAG.json (one file per process) when it
finishes, with the test-set outcomes, the round history and the wall time.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from backend.learning.architecture import architecture_to_dict  # noqa: E402
from backend.learning.dagger import run_offline  # noqa: E402
from backend.learning.evaluation import evaluate, score_confidence_interval  # noqa: E402
from backend.learning.policy import PolicyController  # noqa: E402
from backend.learning.spec import RunSpec  # noqa: E402
from backend.sim.scenes import TEST_SET, VALIDATION_SET  # noqa: E402

SEED_BASE = 3000  # run seeds 3000, 3001, ... (scenes, tiers' noise, initial weights, training)

# The 20 sim_expert roll-outs of the BC and DAgger conditions, one keypoint network.
_BC_20 = {"tiers": [{"tier": "sim_expert", "demos": 20}], "rollouts_per_round": 20, "members": 1}
_DAGGER_20 = {
    "tiers": [{"tier": "sim_expert", "demos": 20}],
    "epsilon": 0.0,  # run every round: the comparison is at the same number of labels
    "members": 1,
    "shift": 0,  # as run before the shift augmentation was the default
}
_CARRY_ON = {"sim_expert": {"carry_on": True}}  # the expert that also tries reaching on
_HOLD_TURN = {"sim_expert": {"hold_turn": True}}  # the expert that keeps its first table angle
# The turn chosen among candidate lanes, shifts up to 4 px; DAgger in rounds of 5.
_TC = {"shift": 4, "architecture": {"turn_candidates": True}}
_BC_TC = {**_BC_20, **_TC}
_DAGGER_TC = {**_DAGGER_20, "rollouts_per_round": 5, **_TC}
CONDITIONS: dict[str, dict[str, Any]] = {
    "bc_sim_expert_20": {**_BC_20, "shift": 0},  # as run before the shifts were the default
    # the same, with the median of 3 keypoint networks
    "bc_sim_expert_20_median3": {**_BC_20, "members": 3, "shift": 0},
    # β 0.5: the best of the DAgger-defaults study on the validation set
    "dagger_sim_expert_20": {**_DAGGER_20, "rollouts_per_round": 5, "beta": 0.5},
    "analytical_only": {
        "tiers": [{"tier": "analytical", "demos": 30}],
        "rollouts_per_round": 10,
        "epsilon": 0.0,
        "members": 1,
        "shift": 0,  # as run before the shift augmentation was the default
    },
    "bc_sim_expert_20_shift4": {**_BC_20, "shift": 4},  # BC with the shifts, the default since
    "analytical_only_100": {  # the same with 100 roll-outs (10 rounds) and today's defaults
        "tiers": [{"tier": "analytical", "demos": 100}],
        "rollouts_per_round": 10,
        "epsilon": 0.0,
        "members": 1,
    },
    # The same, run again on the code of 18 Dec's fourth session (the network's defaults and
    # the simulated tiers' grasp changed since the first run).
    "analytical_only_100_again": {
        "tiers": [{"tier": "analytical", "demos": 100}],
        "rollouts_per_round": 10,
        "epsilon": 0.0,
        "members": 1,
    },
    # BC with the defaults since 18 Dec (the keypoint network also reads the goal's offset from
    # the gripper; the simulated expert makes its grasp to the plan's depth): the same
    # specification as bc_sim_expert_20_shift4, run with today's code.
    "bc_sim_expert_20_gripper_goal": {**_BC_20, "shift": 4},
    # DAgger with the same defaults; β 0.9, the better of 0.5 (0.00) and 0.9 (1.30) on the
    # validation set with them (dagger-defaults, seed 3000).
    "dagger_sim_expert_20_gripper_goal": {
        **_DAGGER_20,
        "rollouts_per_round": 5,
        "beta": 0.9,
        "shift": 4,
    },
    # The turn chosen among candidate lanes (lanes measured once per frame), which the
    # dagger-defaults study on the validation set ranks above the default network for both BC
    # (1.90 against 1.57) and DAgger at β 0.9 (1.73 against 1.30), 2 seeds each.
    "bc_sim_expert_20_turn_candidates": {
        **_BC_TC,
    },
    "dagger_sim_expert_20_turn_candidates": {
        **_DAGGER_TC,
        "beta": 0.9,
    },
    # Retrained from fresh weights each round: the best DAgger on the validation set in the
    # dagger-defaults study of 18 Dec, a fourth session (1.80 against warm starts' 1.73; β 0.7
    # 1.70, β 0.5 with the cut at divergence 1.00, 10 a round at β 0.5 1.55; 2 seeds each).
    "dagger_sim_expert_20_turn_candidates_retrain": {
        **_DAGGER_TC,
        "beta": 0.9,
        "warm_start": False,
    },
    "bc_sim_expert_20_paper": {
        "tiers": [{"tier": "sim_expert", "demos": 20}],
        "rollouts_per_round": 20,
        "network": "paper",
        "min_iterations": 300,
        "max_iterations": 300,
        "learning_rate": 6.25e-5,
    },
}


DAGGER_DEFAULTS: dict[str, dict[str, Any]] = {
    "5 a round, β 0, warm start": {**_DAGGER_20, "rollouts_per_round": 5},
    "10 a round, β 0, warm start": {**_DAGGER_20, "rollouts_per_round": 10},
    "5 a round, β 0.5, warm start": {**_DAGGER_20, "rollouts_per_round": 5, "beta": 0.5},
    "5 a round, β 0.9, warm start": {**_DAGGER_20, "rollouts_per_round": 5, "beta": 0.9},
    "5 a round, β 0, retrain": {**_DAGGER_20, "rollouts_per_round": 5, "warm_start": False},
    # Today's defaults (18 Dec: the gripper-goal network, shifts 4, the expert that makes its
    # grasp to depth).
    "5 a round, β 0.5, warm start, gripper goal": {
        **_DAGGER_20,
        "rollouts_per_round": 5,
        "beta": 0.5,
        "shift": 4,
    },
    "5 a round, β 0.9, warm start, gripper goal": {
        **_DAGGER_20,
        "rollouts_per_round": 5,
        "beta": 0.9,
        "shift": 4,
    },
    # 18 Dec, a later session: β 0, as the paper's experiments run every tier after its first
    # round (where expert_only fell from 1.65 to 0.20 on the test set at its first on-policy
    # round); with the turn chosen among candidate lanes, whose clutter the network then reads
    # (a learner that can tell a blocked lane from a clear one, which the on-policy labels'
    # "pull back and turn" needs).
    "5 a round, β 0, warm start, gripper goal": {
        **_DAGGER_20,
        "rollouts_per_round": 5,
        "shift": 4,
    },
    "5 a round, β 0, warm start, gripper goal, turn candidates": {
        **_DAGGER_TC,
    },
    # From 0288bf7 on, training measures the candidate lanes once per frame, unshifted (before,
    # on each batch's shifted frames, as the condition above ran), and BC beside DAgger on the
    # same machine.
    "BC, 20 demos, gripper goal": {**_BC_20, "shift": 4},
    "BC, 20 demos, gripper goal, turn candidates (lanes once)": {
        **_BC_TC,
    },
    "5 a round, β 0, warm start, gripper goal, turn candidates (lanes once)": {
        **_DAGGER_TC,
    },
    "5 a round, β 0.9, warm start, gripper goal, turn candidates (lanes once)": {
        **_DAGGER_TC,
        "beta": 0.9,
    },
    # The expert that also tries reaching on at the table's present angle (sim_expert
    # carry_on; the conditions above ran without it).
    "BC, 20 demos, gripper goal, turn candidates (lanes once), expert carrying on": {
        **_BC_TC,
        "supervisors": _CARRY_ON,
    },
    "5 a round, β 0, warm start, gripper goal, turn candidates (lanes once), expert carrying on": {
        **_DAGGER_TC,
        "supervisors": _CARRY_ON,
    },
    # 18 Dec, a third session: on-policy roll-outs learned from only until the policy's control
    # has been a step or so from the expert's label (RunSpec.divergence) on 5 frames in a row
    # (RunSpec.label_until_diverged): at β 0 the policy does not follow the label, so the rest
    # of a roll-out repeats "pull back and turn" from states its own mistake led to.
    "5 a round, β 0, warm start, gripper goal, turn candidates (lanes once), until diverged 5": {
        **_DAGGER_TC,
        "label_until_diverged": 5,
    },
    "5 a round, β 0.5, warm start, gripper goal, turn candidates (lanes once), until diverged 5": {
        **_DAGGER_TC,
        "beta": 0.5,
        "label_until_diverged": 5,
    },
    # 18 Dec, a fourth session: is it the warm start? β 0.9's on-policy roll-outs are nearly
    # demonstrations (a tenth of their steps the policy's), yet it scores below BC; here each
    # round retrains from fresh weights, as BC trains once.
    "5 a round, β 0.9, retrain, gripper goal, turn candidates (lanes once)": {
        **_DAGGER_TC,
        "beta": 0.9,
        "warm_start": False,
    },
    # The control: the same rounds and warm starts with the expert driving every step (β 1),
    # so no roll-out is the policy's: what the rounds cost without any on-policy state.
    "5 a round, β 1, warm start, gripper goal, turn candidates (lanes once)": {
        **_DAGGER_TC,
        "beta": 1.0,
    },
    # Retraining each round with more of the policy's own steps.
    "5 a round, β 0.7, retrain, gripper goal, turn candidates (lanes once)": {
        **_DAGGER_TC,
        "beta": 0.7,
        "warm_start": False,
    },
    "5 a round, β 0.5, retrain, gripper goal, turn candidates (lanes once), until diverged 5": {
        **_DAGGER_TC,
        "beta": 0.5,
        "warm_start": False,
        "label_until_diverged": 5,
    },
    # A better policy before the first on-policy round: 10 demonstrations, then 10 roll-outs.
    "10 a round, β 0.5, retrain, gripper goal, turn candidates (lanes once)": {
        **_DAGGER_20,
        "rollouts_per_round": 10,
        "beta": 0.5,
        "shift": 4,
        "warm_start": False,
        "architecture": {"turn_candidates": True},
    },
    # The expert that keeps to the table angle of its first plan of the scene (sim_expert
    # hold_turn): on a policy's roll-out its labels then ask for the same turn on every frame
    # instead of one re-planned from each state; BC beside it, since its demonstrations change.
    "BC, 20 demos, gripper goal, turn candidates (lanes once), expert holding its turn": {
        **_BC_TC,
        "supervisors": _HOLD_TURN,
    },
    "5 a round, β 0.9, retrain, gripper goal, turn candidates, expert holding its turn": {
        **_DAGGER_TC,
        "beta": 0.9,
        "warm_start": False,
        "supervisors": _HOLD_TURN,
    },
    "5 a round, β 0.5, retrain, gripper goal, turn candidates, expert holding its turn": {
        **_DAGGER_TC,
        "beta": 0.5,
        "warm_start": False,
        "supervisors": _HOLD_TURN,
    },
}
STUDIES: dict[str, tuple[dict[str, dict[str, Any]], Any, str]] = {
    "targets": (CONDITIONS, TEST_SET, "results"),
    "dagger-defaults": (DAGGER_DEFAULTS, VALIDATION_SET, "dagger_defaults"),
}


def _load(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text()) if path.is_file() else {"runs": []}


def _save(results: dict[str, Any], path: Path) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(results, indent=1) + "\n")
    tmp.replace(path)


def _merged(stem: str) -> dict[str, Any]:
    """Every file of a study (one per process that ran part of it) as one list of runs."""
    merged: dict[str, Any] = {"runs": []}
    for path in sorted(HERE.glob(f"{stem}-*.json")):
        data = _load(path)
        merged["runs"] += data["runs"]
        merged["machine"] = data.get("machine", "?")
    return merged


def run(study: str, names: list[str], seeds: list[int], jobs: int, tag: str) -> None:
    conditions, configs, stem = STUDIES[study]
    path = HERE / f"{stem}-{tag}.json"
    results = _load(path)
    done = {(r["name"], r["seed"]) for r in _merged(stem)["runs"]}
    for i in seeds:
        for name in names:
            seed = SEED_BASE + i
            if (name, seed) in done:
                continue
            settings = dict(conditions[name])
            # keypoint settings beyond the run specification's (its network's default shape)
            architecture = settings.pop("architecture", None)
            spec = RunSpec(name=name, seed=seed, **settings)
            initial = spec.initial_policy(**architecture) if architecture else None
            t0 = time.perf_counter()
            policy, history = run_offline(spec, policy=initial, progress=True, processes=jobs)
            trained = time.perf_counter() - t0
            result = evaluate(PolicyController(policy), configs, processes=jobs)
            results["runs"].append(
                {
                    "name": name,
                    "seed": seed,
                    "spec": spec.model_dump(mode="json"),
                    # the run specification names the network; its shape is the code's default
                    "architecture": architecture_to_dict(policy.architecture),
                    "outcomes": result.outcomes,
                    "score": result.score,
                    "labels": sum(r.labels for r in history),
                    "cost": history[-1].cumulative_cost,
                    "history": [r.to_dict() for r in history],
                    "seconds": trained,
                }
            )
            results["machine"] = (
                f"{platform.processor() or platform.machine()}, "
                f"torch {torch.__version__} ({torch.backends.cpu.get_cpu_capability()})"
            )
            _save(results, path)
            print(f"{name} seed {seed}: {study} score {result.score:.2f} ({trained:.0f} s)")


def report(study: str) -> str:
    _, configs, stem = STUDIES[study]
    results = _merged(stem)
    where = (
        "the 20 test configurations (held-out shapes)"
        if configs is TEST_SET
        else "the 20 validation configurations (training shapes)"
    )
    lines = [
        f"# {study}: "
        + (
            "learning targets on the test set"
            if configs is TEST_SET
            else "DAgger settings on the validation set"
        )
        + " — SIMULATION results",
        "",
        f"Score: mean outcome (0–2) on {where}. Mean over "
        "seeds; 95% CI: bootstrap over the episodes of all seeds. Machine: "
        + results.get("machine", "?")
        + ".",
        "",
        "| condition | network | labelled roll-outs | frames learned from | scores per seed (seed) "
        "| mean | 95% CI | train+label s (median) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in dict.fromkeys(r["name"] for r in results["runs"]):
        mine = [r for r in results["runs"] if r["name"] == name]
        outcomes = [o for r in mine for o in r["outcomes"]]
        lo, hi = score_confidence_interval(outcomes)
        per_seed = ", ".join(f"{r['score']:.2f} ({r['seed']})" for r in mine)
        rollouts = sum(t["demos"] for t in mine[0]["spec"]["tiers"])
        labels = ", ".join(f"{r['labels']:,}" for r in mine)
        lines.append(
            f"| {name} | {mine[0]['spec']['network']} | {rollouts} | {labels} | {per_seed} | "
            f"{np.mean([r['score'] for r in mine]):.2f} | [{lo:.2f}, {hi:.2f}] | "
            f"{np.median([r['seconds'] for r in mine]):.0f} |"
        )
    flag = "" if study == "targets" else f" --study {study}"
    lines += ["", f"Command: `.venv/bin/python experiments/targets/run.py{flag} --seeds 3`", ""]
    text = "\n".join(lines)
    (HERE / f"{stem}.md").write_text(text)
    return text


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 (run seed 3000 + i)")
    parser.add_argument("--first-seed", type=int, default=0, help="start at seed i instead of 0")
    parser.add_argument("--tag", default="0", help="this process's results file: STUDY-TAG.json")
    parser.add_argument("--study", choices=list(STUDIES), default="targets")
    parser.add_argument("--only", nargs="*")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (2 oversubscribe)")
    parser.add_argument("--report", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    conditions = STUDIES[args.study][0]
    unknown = set(args.only or ()) - set(conditions)
    if unknown:
        parser.error(f"unknown conditions for {args.study}: {', '.join(sorted(unknown))}")
    if not args.report:
        seeds = list(range(args.first_seed, args.seeds))
        run(args.study, args.only or list(conditions), seeds, args.jobs, args.tag)
    print(report(args.study))


if __name__ == "__main__":
    main()
