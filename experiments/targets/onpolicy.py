"""Do on-policy labels from the simulated expert help behaviour cloning? — SIMULATION results.

DAgger adds, to the demonstrations, the expert's labels on the states the policy itself visits.
This study isolates that one step on the validation configurations (training shapes):

1. behaviour cloning on the architecture search's 20 sim_expert demonstrations
   (experiments/architecture/data, made by `experiments/architecture/run.py data --demos 20`),
   with the default network and training settings; scored on the validation set;
2. that policy rolls out from ROLLOUTS new training-shape scenes, with sim_expert riding along
   and labelling every visited state (DAgger's round, β = 0);
3. retrained on demonstrations + on-policy labels, from the BC weights (`warm`) and from a fresh
   initialisation (`fresh`); each scored on the validation set.

    onpolicy.py [--seeds 1] [--first-seed 0] [--rollouts 10] [--jobs 2] [--variant NAME]
                [--retrain warm fresh]

Variants (VARIANTS): "shift 0" (today's network trained without random shifts, as before they
became the default; files onpolicy-SEED.json), "default", "table frame" (the network also reads
the frame turned back by the table's angle), "default, still frames once" (of each run of
on-policy frames where the robot stands still, only the first is kept: a policy that stalls
otherwise adds the same state with the same label dozens of times), "default, expert takes
over at E" (the expert drives from the first step where its label and the policy's control
differ by more than E on a joint, as in HG-DAgger: the labels are where the policy went wrong and
the expert's recovery), "default, retrained on the demonstrations alone" (the control: no
roll-outs added). Results per seed and
variant go to PREFIX-SEED.json as each finishes, so a run resumes per seed; onpolicy.md is the
table.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from backend.learning import preprocess  # noqa: E402
from backend.learning.dataset import LabelledDataset  # noqa: E402
from backend.learning.demos import demo_configs  # noqa: E402
from backend.learning.evaluation import evaluate, score_confidence_interval  # noqa: E402
from backend.learning.policy import Policy, PolicyController, build_policy  # noqa: E402
from backend.learning.rollouts import rollout  # noqa: E402
from backend.learning.training import TrainingConfig, train  # noqa: E402
from backend.sim.scenes import VALIDATION_SET  # noqa: E402
from backend.supervisors.registry import make_supervisor  # noqa: E402

DEMOS = HERE.parents[0] / "architecture" / "data" / "sim_expert.npz"
SCENE_SEED = 7000  # the on-policy roll-outs' scenes (training shapes), apart from the demos'


def _labelled_rollout(
    job: tuple[bytes, int, int, float | None],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int | None]:
    import pickle

    torch.set_num_threads(1)
    payload, i, seed, takeover = job
    policy = pickle.loads(payload)
    config = demo_configs(i + 1, seed)[i]
    r = rollout(
        PolicyController(policy),
        config,
        seed=seed + i,
        supervisor=make_supervisor("sim_expert"),
        takeover=takeover,
    )
    packed = preprocess.pack_frames(preprocess.binarise(r.frames))
    return packed, r.states, r.supervisor_controls, r.outcome, r.takeover_step


@dataclass(frozen=True)
class Variant:
    prefix: str  # its files' prefix
    network: dict = field(default_factory=dict)  # build_policy settings
    training: dict = field(default_factory=dict)  # TrainingConfig settings
    still_once: bool = False  # of each run of still on-policy frames, only the first
    # The roll-out's takeover threshold (rollouts.rollout): the expert drives from the first step
    # where its label and the policy's control differ by more than this on a joint.
    takeover: float | None = None
    # False: the control, retrained as the others are but with no roll-outs added (what
    # retraining alone does to the score).
    rollouts: bool = True


VARIANTS: dict[str, Variant] = {
    "shift 0": Variant("onpolicy", training={"shift": 0}),
    "default": Variant("onpolicy-default"),
    "table frame": Variant("onpolicy-table-frame", network={"table_frame": True}),
    "default, still frames once": Variant("onpolicy-default-still-once", still_once=True),
    "default, expert takes over at 0.5": Variant("onpolicy-takeover-0.5", takeover=0.5),
    "default, expert takes over at 1.0": Variant("onpolicy-takeover-1.0", takeover=1.0),
    "default, retrained on the demonstrations alone": Variant(
        "onpolicy-no-rollouts", rollouts=False
    ),
}
# A frame is "still" when no joint moved by more than this since the last kept frame.
STILL_TOLERANCE = np.array([1e-3, 1e-4, 1e-4, 1e-3])  # rad, m, m, rad
BC_POLICIES = DEMOS.parent / "policies"  # the BC policy of a seed, shared by same-network variants


def moving_frames(states: np.ndarray) -> np.ndarray:
    """Mask of a roll-out's frames to keep: the first, and each where the robot has moved since
    the last kept one."""
    keep = np.zeros(len(states), dtype=bool)
    last = None
    for t, state in enumerate(states):
        if last is None or np.any(np.abs(state - last) > STILL_TOLERANCE):
            keep[t], last = True, state
    return keep


def run_seed(seed: int, rollouts: int, jobs: int, variant: str, retrains: tuple[str, ...]) -> dict:
    import multiprocessing
    import pickle

    full = LabelledDataset.load(DEMOS)
    demos = full.subset(full.rollout_ids < 20)
    torch.manual_seed(seed)
    v = VARIANTS[variant]
    settings, training = v.network, v.training
    t0 = time.perf_counter()
    key = hashlib.sha1(json.dumps([settings, training], sort_keys=True).encode()).hexdigest()
    cached = BC_POLICIES / f"onpolicy-bc-{key[:10]}-{seed}.pt"
    if cached.is_file():
        policy = Policy.load(cached)
    else:
        policy = build_policy("keypoint", members=1, **settings)
        train(policy, demos, TrainingConfig(seed=seed, progress=False, **training))
        policy.save(cached, version=0)
    scores = {"bc": evaluate(PolicyController(policy), VALIDATION_SET, processes=jobs).outcomes}
    print(f"seed {seed}: BC {np.mean(scores['bc']):.2f}", flush=True)

    payload = pickle.dumps(policy)
    rollouts = rollouts if v.rollouts else 0
    work = [(payload, i, SCENE_SEED + 100 * seed, v.takeover) for i in range(rollouts)]
    with multiprocessing.get_context("spawn").Pool(jobs) as pool:
        done = pool.map(_labelled_rollout, work)
    aggregate = LabelledDataset(capacity=len(demos) + sum(len(d[0]) for d in done))
    aggregate.add_packed(
        demos.packed, demos.controls, states=demos.states, tier="sim_expert",
        rollout_id=demos.rollout_ids,
    )  # fmt: skip
    for i, (packed, states, labels, *_) in enumerate(done):
        keep = moving_frames(states) if v.still_once else slice(None)
        aggregate.add_packed(
            packed[keep],
            LabelledDataset.normalised(labels[keep], len(states[keep])),
            states=states[keep],
            tier="sim_expert",
            rollout_id=100 + i,
        )
    for name in retrains:
        if name == "warm":
            retrained = pickle.loads(payload)
        else:
            torch.manual_seed(seed + 1)
            retrained = build_policy("keypoint", members=1, **settings)
        train(retrained, aggregate, TrainingConfig(seed=seed + 1, progress=False, **training))
        scores[name] = evaluate(
            PolicyController(retrained), VALIDATION_SET, processes=jobs
        ).outcomes
        print(f"seed {seed}: + on-policy, {name} {np.mean(scores[name]):.2f}", flush=True)
    return {
        "seed": seed,
        "variant": variant,
        "rollouts": rollouts,
        "onpolicy_outcomes": [d[3] for d in done],
        "takeover_steps": [d[4] for d in done],
        "outcomes": scores,
        "seconds": time.perf_counter() - t0,
    }


def report() -> str:
    runs = [json.loads(p.read_text()) for p in sorted(HERE.glob("onpolicy*-[0-9]*.json"))]
    lines = [
        "# On-policy labels from sim_expert added to behaviour cloning — SIMULATION results",
        "",
        "Validation set (20 configurations, training shapes). BC: 20 sim_expert demonstrations; "
        "then the BC policy's own roll-outs labelled by sim_expert are added and the policy "
        "retrained. 95% CI: bootstrap over the episodes of all seeds.",
        "",
        "| variant | policy | labelled roll-outs | scores per seed (seed) | mean | 95% CI |",
        "|---|---|---|---|---|---|",
    ]
    for variant in VARIANTS:
        mine = [r for r in runs if r.get("variant", "shift 0") == variant]
        for name, label in (
            ("bc", "BC"),
            ("warm", "+ on-policy, warm"),
            ("fresh", "+ on-policy, fresh"),
        ):
            have = [r for r in mine if name in r["outcomes"]]
            if not have:
                continue
            outcomes = [o for r in have for o in r["outcomes"][name]]
            lo, hi = score_confidence_interval(outcomes)
            per_seed = ", ".join(f"{np.mean(r['outcomes'][name]):.2f} ({r['seed']})" for r in have)
            n = 20 + (0 if name == "bc" else have[0]["rollouts"])
            lines.append(
                f"| {variant} | {label} | {n} | {per_seed} | {np.mean(outcomes):.2f} "
                f"| [{lo:.2f}, {hi:.2f}] |"
            )
    lines += [
        "",
        "Command: `.venv/bin/python experiments/targets/onpolicy.py --seeds N --variant NAME`",
        "",
    ]
    text = "\n".join(lines)
    (HERE / "onpolicy.md").write_text(text)
    return text


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--rollouts", type=int, default=10)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--variant", choices=list(VARIANTS), default="default")
    parser.add_argument(
        "--retrain", nargs="+", choices=("warm", "fresh"), default=["warm", "fresh"]
    )
    parser.add_argument("--report", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if not args.report:
        if not DEMOS.is_file():
            parser.error(f"{DEMOS} is missing: run experiments/architecture/run.py data first")
        prefix = VARIANTS[args.variant].prefix
        for seed in range(args.first_seed, args.seeds):
            path = HERE / f"{prefix}-{seed}.json"
            if not path.is_file():
                result = run_seed(seed, args.rollouts, args.jobs, args.variant, tuple(args.retrain))
                path.write_text(json.dumps(result) + "\n")
    print(report())


if __name__ == "__main__":
    main()
