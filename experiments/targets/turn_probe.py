"""Is the table's turn the decision behaviour cloning gets wrong? — SIMULATION results.

The simulated expert is close to a fixed rule of the scene (measured here: its total turn of the
table on each demonstration's scene against the by-eye rule's, sim_crowd.clearest_approach, and
against the expert run with two other seeds). The learner has 20 scenes to learn that rule from.
This probe swaps one part of the control between the BC policy and the expert, on the validation
configurations (training shapes):

- "policy": the BC policy alone;
- "policy, expert's turn": the policy's rotation, extension and gripper, the expert's turntable;
- "expert, policy's turn": the expert's rotation and extension (the gripper: the policy's), the
  policy's turntable;
- "expert": the expert alone (with the policy's gripper, as its labels have).

The BC policies are onpolicy.py's ("default" network; trained there if not cached).

    turn_probe.py [--seeds 3] [--jobs 2] [--report]

Writes turn_probe.json and turn_probe.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from backend.learning.dataset import LabelledDataset  # noqa: E402
from backend.learning.demos import demo_configs  # noqa: E402
from backend.learning.evaluation import evaluate, score_confidence_interval  # noqa: E402
from backend.learning.policy import Policy  # noqa: E402
from backend.learning.rollouts import rollout  # noqa: E402
from backend.sim.scenes import VALIDATION_SET  # noqa: E402
from backend.supervisors.evaluate import make_env  # noqa: E402
from backend.supervisors.sim_crowd import DEFAULT_DEPTH, clearest_approach  # noqa: E402
from backend.supervisors.sim_expert import SimExpertSupervisor  # noqa: E402

TURN = 3  # the turntable's component of a control
MODES = ("policy", "policy, expert's turn", "expert, policy's turn", "expert")


class Swapped:
    """The BC policy and the expert, each driving the components `mode` gives it."""

    def __init__(self, policy: Policy, mode: str) -> None:
        self.policy, self.mode, self.expert = policy, mode, SimExpertSupervisor()
        self.cost_per_demo = 0.0

    def reset(self, seed: int | None = None) -> None:
        self.expert.reset(seed=seed)

    def control(self, obs) -> np.ndarray:
        own = np.asarray(self.policy.act(obs.frame, obs.state), dtype=np.float64)
        if self.mode == "policy":
            return own
        expert = np.asarray(self.expert.control(obs), dtype=np.float64)
        expert[2] = own[2]  # the expert never commands the gripper (sim_expert's doc)
        if self.mode == "expert":
            return expert
        if self.mode == "policy, expert's turn":
            own[TURN] = expert[TURN]
            return own
        expert[TURN] = own[TURN]
        return expert


def expert_consistency() -> list[dict]:
    """Per demonstration scene: the expert's total turn, the by-eye rule's, two other seeds'."""
    demos = LabelledDataset.load(HERE.parents[0] / "architecture" / "data" / "sim_expert.npz")
    env = make_env()
    rows = []
    for i, config in enumerate(demo_configs(20, 1000)):
        states = demos.states[demos.rollout_ids == i]
        env.reset(seed=1000 + i, options={"config": config})
        world = env.unwrapped.world
        eye, _ = clearest_approach(world, depth=DEFAULT_DEPTH, opening=float(world.state[2]))
        others = [
            rollout(SimExpertSupervisor(seed=s), config, seed=1000 + i + 100 * s).states
            for s in (1, 2)
        ]
        rows.append(
            {
                "scene": i,
                "demo_turn": float(states[-1, TURN] - states[0, TURN]),
                "by_eye_turn": float(eye.turntable - world.state[TURN]),
                "other_seeds_turn": [float(s[-1, TURN] - s[0, TURN]) for s in others],
            }
        )
    env.close()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--report", action="store_true", help="only write the table")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = HERE / "turn_probe.json"
    result = json.loads(out.read_text()) if out.is_file() else {"scores": {}}
    if args.report:
        print(report(result))
        return
    if "consistency" not in result:
        result["consistency"] = expert_consistency()
        out.write_text(json.dumps(result, indent=1) + "\n")
    bc = sorted((HERE.parents[0] / "architecture" / "data" / "policies").glob("onpolicy-bc-*"))
    for seed in range(args.seeds):
        path = next((p for p in bc if p.stem.endswith(f"-{seed}")), None)
        if path is None:
            parser.error(f"no BC policy of seed {seed}: run onpolicy.py --seeds {seed + 1} first")
        policy = Policy.load(path)
        for mode in MODES:
            key = f"{mode} | {seed}"
            if key in result["scores"]:
                continue
            outcomes = evaluate(Swapped(policy, mode), VALIDATION_SET, processes=args.jobs)
            result["scores"][key] = outcomes.outcomes
            print(f"seed {seed}, {mode}: {np.mean(outcomes.outcomes):.2f}", flush=True)
            out.write_text(json.dumps(result, indent=1) + "\n")
    print(report(result))


def report(result: dict) -> str:
    rows = result["consistency"]
    turns = [r["demo_turn"] for r in rows]
    near = sum(abs(r["demo_turn"] - r["by_eye_turn"]) <= 0.15 for r in rows)
    same = sum(all(abs(o - r["demo_turn"]) <= 0.15 for o in r["other_seeds_turn"]) for r in rows)
    lines = [
        "# Which decision does behaviour cloning get wrong? — SIMULATION results",
        "",
        "The expert on the 20 demonstration scenes (training shapes, seeds 1000+): its total turn "
        f"of the table is within 0.15 rad of the by-eye rule's on {near} of {len(rows)} scenes "
        f"and the same (within 0.15 rad) with two other expert seeds on {same} of {len(rows)}; "
        "the turns range from "
        f"{min(turns):+.2f} to {max(turns):+.2f} rad.",
        "",
        "Validation set (20 configurations, training shapes); the BC policies of onpolicy.py "
        "(default network, 20 sim_expert demonstrations). 95% CI: bootstrap over the episodes of "
        "all seeds.",
        "",
        "| who drives what | scores per seed (seed) | mean | 95% CI |",
        "|---|---|---|---|",
    ]
    for mode in MODES:
        have = sorted(
            (int(k.split(" | ")[1]), v)
            for k, v in result["scores"].items()
            if k.startswith(mode + " |")
        )
        if not have:
            continue
        outcomes = [o for _, v in have for o in v]
        lo, hi = score_confidence_interval(outcomes)
        per_seed = ", ".join(f"{np.mean(v):.2f} ({s})" for s, v in have)
        lines.append(f"| {mode} | {per_seed} | {np.mean(outcomes):.2f} | [{lo:.2f}, {hi:.2f}] |")
    lines += ["", "Command: `.venv/bin/python experiments/targets/turn_probe.py --seeds 3`", ""]
    text = "\n".join(lines)
    (HERE / "turn_probe.md").write_text(text)
    return text


if __name__ == "__main__":
    main()
