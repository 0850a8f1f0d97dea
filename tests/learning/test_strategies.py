"""The three switching strategies build exactly the dataset DESIGN.md §3 specifies; warm start
or a fresh initialisation before each round's retraining.

The hierarchy here is analytical (2 rounds) -> crowd (2 rounds). The crowd's labels are made so
that the agreement set is known: on even steps the label's rotation and extension (what people
correct, and so what is compared for a human tier) equal the policy's own, though its gripper
does not; on odd steps its rotation is the opposite extreme (a distance of at least 0.5 > ε̃).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from backend.learning import preprocess
from backend.learning.dagger import HierarchicalDAgger
from backend.learning.policy import PaperArchitecture, PolicyController, build_policy
from backend.learning.rollouts import rollout
from backend.learning.spec import RunSpec
from backend.sim.limits import STEP_BOUNDS, T, normalise_control
from backend.supervisors.analytical import AnalyticalSupervisor

TINY = PaperArchitecture(conv_channels=2, kernel=11, hidden=16, stride=8)
EVEN = np.arange(T) % 2 == 0


@pytest.fixture(autouse=True)
def one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # a tiny network runs faster on one thread
    yield
    torch.set_num_threads(before)


def crowd_labels(own: np.ndarray) -> np.ndarray:
    """Agrees with the policy on even steps (differing only in the gripper, which people do not
    correct, so it is not compared), and turns the other way on odd ones."""
    labels = own.copy()
    labels[EVEN, 2] = np.where(own[EVEN, 2] > 0, -STEP_BOUNDS[2], STEP_BOUNDS[2])
    odd = ~EVEN
    away = np.where(own[odd, 0] > 0, -STEP_BOUNDS[0], STEP_BOUNDS[0])
    labels[odd, 0] = away
    return labels


def run(strategy: str, second: str = "crowd"):
    """Drive the loop to the end; return it and each round's (tier, frames, labels, own, ids)."""
    torch.manual_seed(0)
    loop = HierarchicalDAgger(
        RunSpec(
            name="strategies",
            tiers=[{"tier": "analytical", "demos": 2}, {"tier": second, "demos": 2}],
            strategy=strategy,
            epsilon=0.0,
            rollouts_per_round=1,
            min_iterations=1,
            max_iterations=1,
            batch_size=8,
            clutter=(0, 2),
        ),
        build_policy(TINY),
    )
    analytical = AnalyticalSupervisor()
    rounds, weights_after = [], None
    while (plan := loop.plan_round()) is not None:
        if weights_after is not None and plan.round == 1:
            # Moving up keeps the weights (every strategy does).
            for a, b in zip(loop.policy.parameters(), weights_after, strict=True):
                assert torch.equal(a, b)
        done = [
            rollout(
                PolicyController(loop.policy),
                s.config,
                seed=s.seed,
                beta=plan.beta,
                supervisor=analytical,
            )
            for s in plan.rollouts
        ]
        if plan.tier == "analytical":
            labels = [r.supervisor_controls for r in done]
        else:
            labels = [crowd_labels(r.policy_controls) for r in done]
        loop.complete_round(plan, done, labels)
        weights_after = [p.detach().clone() for p in loop.policy.parameters()]
        for spec, r, lab in zip(plan.rollouts, done, labels, strict=True):
            rounds.append((plan.tier, r.frames, lab, r.policy_controls, spec.rollout_id))
    return loop, rounds


def assert_dataset(loop, rows) -> None:
    """The loop's dataset holds exactly these (tier, frames, controls, rollout id, steps) rows."""
    dataset = loop.dataset
    frames = np.concatenate([r[1] for r in rows])
    controls = np.concatenate([r[2] for r in rows])
    assert len(dataset) == len(frames)
    assert np.array_equal(dataset.packed, preprocess.pack_frames(preprocess.binarise(frames)))
    expected = np.clip(normalise_control(controls), -1, 1).astype(np.float32)
    assert np.array_equal(dataset.controls, expected)
    assert list(dataset.tiers) == [r[0] for r in rows for _ in range(len(r[1]))]
    assert np.array_equal(dataset.rollout_ids, np.concatenate([[r[3]] * len(r[1]) for r in rows]))
    assert np.array_equal(dataset.ts, np.concatenate([r[4] for r in rows]))


def as_rows(rounds, tiers):
    return [(tier, f, lab, rid, np.arange(T)) for tier, f, lab, _, rid in rounds if tier in tiers]


def test_aggregate_keeps_every_label_of_every_tier():
    loop, rounds = run("aggregate")
    assert_dataset(loop, as_rows(rounds, {"analytical", "crowd"}))
    assert [r.agreement_labels for r in loop.history] == [0, 0, 0, 0]
    assert [r.dataset_size for r in loop.history] == [T, 2 * T, 3 * T, 4 * T]


def test_transfer_keeps_only_the_weights_and_restarts_the_data_with_the_new_tier():
    loop, rounds = run("transfer")
    assert_dataset(loop, as_rows(rounds, {"crowd"}))
    assert [r.dataset_size for r in loop.history] == [T, 2 * T, T, 2 * T]


def test_transfer_agree_adds_the_policys_controls_where_the_new_tier_agrees():
    loop, rounds = run("transfer_agree")
    rows = []
    for tier, frames, labels, own, rid in rounds:
        if tier != "crowd":
            continue
        rows.append((tier, frames, labels, rid, np.arange(T)))
        # The crowd agrees with the policy on even steps: those states get the policy's control.
        rows.append((tier, frames[EVEN], own[EVEN], rid, np.arange(T)[EVEN]))
    assert_dataset(loop, rows)
    half = T // 2
    assert [r.agreement_labels for r in loop.history] == [0, 0, half, half]
    assert [r.dataset_size for r in loop.history] == [T, 2 * T, T + half, 2 * (T + half)]


def test_transfer_agree_compares_all_four_components_for_a_programmatic_tier():
    # The same labels from a simulated tier: its gripper differs on even steps, so no state
    # agrees, and the dataset is the new tier's labels alone.
    loop, rounds = run("transfer_agree", second="sim_crowd")
    assert [r.agreement_labels for r in loop.history] == [0, 0, 0, 0]
    assert_dataset(loop, as_rows(rounds, {"sim_crowd"}))


@pytest.mark.parametrize("warm_start", [True, False])
def test_warm_start_continues_from_the_weights_and_cold_retrains_from_a_fresh_init(warm_start):
    """Two runs alike but for their initial weights: retrained from a fresh initialisation
    (warm_start=False) they end a round with the same weights; continued, they do not."""
    spec = RunSpec(
        name="warm",
        tiers=[{"tier": "analytical", "demos": 1}],
        rollouts_per_round=1,
        min_iterations=1,
        max_iterations=1,
        batch_size=8,
        clutter=(0, 2),
        warm_start=warm_start,
    )
    trained = []
    for init in (1, 2):
        torch.manual_seed(init)
        loop = HierarchicalDAgger(spec, build_policy(TINY))
        plan = loop.plan_round()
        analytical = AnalyticalSupervisor()
        done = [
            rollout(analytical, s.config, seed=s.seed, supervisor=analytical) for s in plan.rollouts
        ]  # the same states and labels for both runs
        loop.complete_round(plan, done, [r.supervisor_controls for r in done])
        trained.append([p.detach().clone() for p in loop.policy.parameters()])
    same = all(torch.equal(a, b) for a, b in zip(*trained, strict=True))
    assert same is not warm_start
