"""What sim_expert's labels on a BC policy's own roll-outs are like — SIMULATION results.

A probe behind onpolicy.py's finding that those labels cost score: BC on the architecture
search's 20 demonstrations (the default network, seed 0), then ROLLOUTS of its roll-outs on
training-shape scenes with sim_expert riding along, and for each:

- takeover: sim_expert given the controls at steps 0, 20, 40 and 60 — does it still end in a
  clean grasp (are the corrections ones that lead somewhere)?
- what the labels say: the share of frames labelled "pull back" (extension < 0) and "turn more
  than half a step", on the roll-outs against the demonstrations;
- the fit: the squared error per control on both kinds of frames, of the BC policy and of the
  policy retrained (warm) on demonstrations + on-policy labels.

    onpolicy_probe.py [--rollouts 8]     # about 6 minutes on 2 cores; prints its figures
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from backend.learning import preprocess  # noqa: E402
from backend.learning.dataset import LabelledDataset  # noqa: E402
from backend.learning.demos import demo_configs  # noqa: E402
from backend.learning.policy import PolicyController, build_policy  # noqa: E402
from backend.learning.rollouts import rollout  # noqa: E402
from backend.learning.training import TrainingConfig, train  # noqa: E402
from backend.sim.limits import T  # noqa: E402
from backend.sim.world import World  # noqa: E402
from backend.supervisors.base import Observation  # noqa: E402
from backend.supervisors.registry import make_supervisor  # noqa: E402

DEMOS = HERE.parents[0] / "architecture" / "data" / "sim_expert.npz"
SCENE_SEED = 7000  # onpolicy.py's on-policy scenes for seed 0
TAKEOVER_STEPS = (0, 20, 40, 60)


def takeover(snapshot: dict, seed: int) -> int:
    """The outcome when sim_expert drives from this snapshot to the episode's end."""
    expert = make_supervisor("sim_expert")
    expert.reset(seed=seed)
    world = World.from_snapshot(snapshot)
    while world.t < T:
        world.step(expert.control(Observation(world.state.copy(), None, world=world)))
    return int(world.outcome())


def fit(policy, data: LabelledDataset) -> np.ndarray:
    """Per-control mean squared error of the policy's normalised controls on the dataset."""
    pooled = data.pooled(policy.architecture.pool)
    states = preprocess.state_features(data.states)
    with torch.no_grad():
        out = torch.cat(
            [
                policy.forward_pooled(policy.pooled_input(pooled[i : i + 200]), states[i : i + 200])
                for i in range(0, len(data), 200)
            ]
        ).numpy()
    return ((out - data.controls) ** 2).mean(axis=0)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--rollouts", type=int, default=8)
    args = parser.parse_args()
    if not DEMOS.is_file():
        parser.error(f"{DEMOS} is missing: run experiments/architecture/run.py data first")
    full = LabelledDataset.load(DEMOS)
    demos = full.subset(full.rollout_ids < 20)
    torch.manual_seed(0)
    bc = build_policy("keypoint", members=1)
    train(bc, demos, TrainingConfig(seed=0, progress=False))

    aggregate = LabelledDataset(capacity=len(demos) + 100 * args.rollouts)
    aggregate.add_packed(
        demos.packed, demos.controls, states=demos.states, tier="sim_expert",
        rollout_id=demos.rollout_ids,
    )  # fmt: skip
    clean_takeovers = 0
    for i, config in enumerate(demo_configs(args.rollouts, SCENE_SEED)):
        r = rollout(
            PolicyController(bc), config, seed=SCENE_SEED + i,
            supervisor=make_supervisor("sim_expert"), keep_worlds=True,
        )  # fmt: skip
        outcomes = [takeover(r.snapshots[t], r.seed) for t in TAKEOVER_STEPS]
        clean_takeovers += sum(o == 2 for o in outcomes)
        print(f"roll-out {i}: policy's outcome {r.outcome}, expert from steps "
              f"{TAKEOVER_STEPS}: {outcomes}", flush=True)  # fmt: skip
        aggregate.add_packed(
            preprocess.pack_frames(preprocess.binarise(r.frames)),
            LabelledDataset.normalised(r.supervisor_controls, len(r)),
            states=r.states, tier="sim_expert", rollout_id=100 + i,
        )  # fmt: skip
    print(f"takeovers ending in a clean grasp: {clean_takeovers} of "
          f"{len(TAKEOVER_STEPS) * args.rollouts}")  # fmt: skip

    on = aggregate.subset(aggregate.rollout_ids >= 100)
    for name, data in (("demonstrations", demos), ("on-policy", on)):
        c = data.controls
        print(f"{name}: 'pull back' {np.mean(c[:, 1] < -1e-3):.1%} of frames, "
              f"'turn > half a step' {np.mean(np.abs(c[:, 3]) > 0.5):.1%}")  # fmt: skip
    warm = copy.deepcopy(bc)
    train(warm, aggregate, TrainingConfig(seed=1, progress=False))
    for label, policy in (("BC", bc), ("retrained", warm)):
        print(f"{label}: squared error per control (rotation, extension, gripper, table) on the "
              f"demonstrations {np.round(fit(policy, demos), 4)}, on the on-policy frames "
              f"{np.round(fit(policy, on), 4)}")  # fmt: skip


if __name__ == "__main__":
    main()
