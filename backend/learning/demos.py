"""Demonstrations: a programmatic tier drives whole roll-outs and labels every frame it saw.

Behaviour cloning and the architecture search train on these (DAgger's first round at β = 1 is
the same thing). Roll-outs run in spawned processes, as evaluation's episodes do; each process
packs its frames before sending them back (2.3 MB a roll-out instead of 19 MB).
"""

from __future__ import annotations

import multiprocessing
import sys
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from backend.learning import preprocess
from backend.learning.dataset import LabelledDataset
from backend.learning.rollouts import rollout
from backend.sim.config import SceneConfig
from backend.sim.scenes import TEST_P_IN_CORRIDOR, TRAINING_CLUTTER, sample_scene
from backend.supervisors.registry import make_supervisor


def demo_configs(
    n: int, seed: int, *, shapes: str = "train", clutter: tuple[int, int] = TRAINING_CLUTTER
) -> list[SceneConfig]:
    """n cluttered scenes drawn like the test set's (clutter often in the way), from `shapes`."""
    return [
        sample_scene(
            np.random.default_rng([seed, i]),
            clutter=clutter,
            shapes=shapes,
            p_in_corridor=TEST_P_IN_CORRIDOR,
            name=f"demo-{seed}-{i}",
        )
        for i in range(n)
    ]


@dataclass
class Demo:
    """One demonstration: packed frames, states and the tier's labels (physical), its outcome."""

    packed: np.ndarray
    states: np.ndarray
    labels: np.ndarray
    outcome: int


def _one_demo(job: tuple[str, SceneConfig, int, float]) -> Demo:
    tier, config, seed, noise = job
    supervisor = make_supervisor(tier)
    r = rollout(supervisor, config, seed=seed, supervisor=supervisor, action_noise=noise)
    packed = preprocess.pack_frames(preprocess.binarise(r.frames))
    # The label is what the tier asked for; under action noise the robot executed something else.
    return Demo(packed, r.states, r.policy_controls, r.outcome)


def collect_demos(
    tier: str,
    configs: Sequence[SceneConfig],
    *,
    seed: int = 0,
    processes: int = 2,
    progress: bool = True,
    noise: float = 0.0,
) -> tuple[LabelledDataset, list[int]]:
    """`tier` demonstrates from each configuration (episode seed `seed + i`); the labelled
    frames (roll-out id i) and each demonstration's outcome. `noise`: rollout's action_noise."""
    jobs = [(tier, config, seed + i, noise) for i, config in enumerate(configs)]
    bar = tqdm(total=len(jobs), desc=f"{tier} demos", file=sys.stderr, disable=not progress)
    if processes <= 1:
        demos = []
        for job in jobs:
            demos.append(_one_demo(job))
            bar.update(1)
    else:
        with multiprocessing.get_context("spawn").Pool(processes) as pool:
            demos = []
            for demo in pool.imap(_one_demo, jobs, chunksize=1):
                demos.append(demo)
                bar.update(1)
    bar.close()
    dataset = LabelledDataset(capacity=sum(len(d.packed) for d in demos))
    for i, d in enumerate(demos):
        dataset.add_packed(
            d.packed,
            LabelledDataset.normalised(d.labels, len(d.labels)),
            states=d.states,
            tier=tier,
            rollout_id=i,
        )
    return dataset, [d.outcome for d in demos]
