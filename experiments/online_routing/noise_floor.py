"""How far can any difference model route? The floor that per-label noise puts under the miss
rate (issue 15's target: ≤ 10% of the disagreements routed to the cheaper tier) — SIMULATION.

A difference model sees the frame and the state; whether one label of the cheaper tier differs
from the top tier's by more than ε̃ also depends on that label's own draw of noise (sim_crowd's
motor noise, lapses, lag, and its per-episode judgement: where it sees the clutter, whether it
bothers to turn the table). So each state has a probability q(s) of a disagreement, and the best
any model of the state can do is to send down the states of least q. This measures q on a
policy's own states, from many draws of the cheaper tier's labels of the same roll-outs, and the
oracle router that knows q:

1. sim_expert demonstrates on DEMOS training-shape scenes; the default network learns from them
   (behaviour cloning, as a run's first round);
2. the policy rolls out on ROLLOUTS other training-shape scenes at β (the expert riding along and
   acting on a β share of the steps, as the paper conditions' later rounds);
3. every frame is labelled (label_rollout, the worker's own labelling of a stored roll-out) by
   sim_expert, by sim_expert again with other seeds (the top tier's own spread), by sim_crowd
   with DRAWS seeds, by sim_crowd without any noise (lag kept: a systematic part of its law),
   and by the analytical tier;
4. per state and pair: q = the share of draws that differ by more than ε̃ on the dearer tier's
   components (the Router's rule). The oracle ranks states by q from half of the draws and is
   scored on the other half (so its ranking does not see the draws it is scored on): for each
   share of states sent down, the share of disagreements it misses, and its false alarms.

    .venv/bin/python experiments/online_routing/noise_floor.py      # writes noise_floor.json

Every setting here was fixed before it ran; no test configuration is used.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from backend.experiments.runner import machine  # noqa: E402
from backend.learning import preprocess  # noqa: E402
from backend.learning.dataset import LabelledDataset  # noqa: E402
from backend.learning.demos import collect_demos, demo_configs  # noqa: E402
from backend.learning.frame_classifier import FrameClassifier, threshold_for_misses  # noqa: E402
from backend.learning.policy import PolicyController, build_policy  # noqa: E402
from backend.learning.rollouts import label_rollout, rollout  # noqa: E402
from backend.learning.routing import HELD_OUT_EVERY  # noqa: E402
from backend.learning.training import TrainingConfig, train  # noqa: E402
from backend.supervisors.agreement import (  # noqa: E402
    EPSILON_TILDE,
    HUMAN_COMPONENTS,
    control_distances,
)
from backend.supervisors.registry import make_supervisor  # noqa: E402

DEMO_SEED, SCENE_SEED, LABEL_SEED = 8100, 8200, 8300
MISS_TARGET = 0.10
CONFIDENCE = 0.95  # RunSpec.miss_confidence for the confident rule
SHARES = (0.05, 0.1, 0.2, 0.3, 0.5)
OVERLAP_SIZES = (2, 5, 10, 15)  # roll-outs the difference model learns from
CACHE = HERE / "data"  # the roll-outs and their labels (git-ignored: experiments/*/data/)
NOISELESS_CROWD = {"motor_noise": 0.0, "p_lapse": 0.0, "p_no_detour": 0.0, "judgement_noise": 0.0}


def labels_by(tier: str, done, seed: int, **settings) -> np.ndarray:
    """The tier's labels of every frame of the roll-out, its noise drawn from `seed`."""
    return label_rollout(make_supervisor(tier, **settings), dataclasses.replace(done, seed=seed))


def differ(a: np.ndarray, b: np.ndarray, eps: float) -> np.ndarray:
    """Per frame: do the labels differ by more than ε̃ on what people (and sim tiers) correct?"""
    return control_distances(a, b, HUMAN_COMPONENTS) > eps


def oracle_curve(rank_q: np.ndarray, score_q: np.ndarray) -> dict:
    """States sent down in increasing rank_q; misses and false alarms scored with score_q (the
    expected share of disagreements among the states sent down, and of agreements sent up)."""
    order = np.argsort(rank_q, kind="stable")
    q = score_q[order]
    n, total_yes, total_no = len(q), q.sum(), (1 - q).sum()
    misses = np.concatenate([[0.0], np.cumsum(q)]) / max(total_yes, 1e-12)
    alarms = (total_no - np.concatenate([[0.0], np.cumsum(1 - q)])) / max(total_no, 1e-12)
    at_share = {
        f"{s:g}": {"miss": float(misses[round(s * n)]), "false_alarm": float(alarms[round(s * n)])}
        for s in SHARES
    }
    within = np.flatnonzero(misses <= MISS_TARGET)
    best = int(within.max()) if within.size else 0
    return {
        "disagreement_rate": float(q.mean()),
        "at_share_sent_down": at_share,
        "largest_share_sent_down_within_target": best / n,
        "false_alarm_there": float(alarms[best]),
    }


def pair_summary(draws: np.ndarray) -> dict:
    """draws: (K, N) bool disagreements of K label draws on N states."""
    k = draws.shape[0] // 2
    q_all = draws.mean(axis=0)
    return {
        "states": int(draws.shape[1]),
        "draws": int(draws.shape[0]),
        "disagreement_rate": float(q_all.mean()),
        "states_never_differing": float(np.mean(q_all == 0)),
        "states_always_differing": float(np.mean(q_all == 1)),
        "states_sometimes": float(np.mean((q_all > 0) & (q_all < 1))),
        "oracle": oracle_curve(draws[:k].mean(axis=0), draws[k:].mean(axis=0)),
    }


def collect(args: argparse.Namespace) -> dict[str, np.ndarray]:
    """Steps 1-3: the policy's roll-outs (frames packed, states) and every tier's labels of them."""
    torch.manual_seed(0)
    demos, _ = collect_demos(
        "sim_expert", demo_configs(args.demos, DEMO_SEED), seed=DEMO_SEED, progress=False
    )
    policy = build_policy()
    train(policy, demos, TrainingConfig(seed=0, progress=False))
    rows: dict[str, list] = {k: [] for k in ("packed", "states", "rollout", "expert", "crowd")}
    rows |= {"clean": [], "auto": [], "outcomes": []}
    for i, config in enumerate(demo_configs(args.rollouts, SCENE_SEED)):
        done = rollout(
            PolicyController(policy),
            config,
            seed=SCENE_SEED + i,
            beta=args.beta,
            supervisor=make_supervisor("sim_expert"),
            keep_worlds=True,
        )
        seed = LABEL_SEED + 100 * i
        rows["packed"].append(preprocess.pack_frames(preprocess.binarise(done.frames)))
        rows["states"].append(done.states)
        rows["rollout"].append(np.full(len(done), i))
        rows["expert"].append(
            np.stack([labels_by("sim_expert", done, seed + j) for j in range(args.expert_draws)])
        )
        rows["crowd"].append(
            np.stack([labels_by("sim_crowd", done, seed + j) for j in range(args.draws)])
        )
        rows["clean"].append(labels_by("sim_crowd", done, seed, **NOISELESS_CROWD))
        rows["auto"].append(labels_by("analytical", done, seed))
        rows["outcomes"].append(done.outcome)
        print(f"roll-out {i}: outcome {done.outcome}", flush=True)
    data = {k: np.concatenate(v, axis=1 if k in ("expert", "crowd") else 0)
            for k, v in rows.items() if k != "outcomes"}  # fmt: skip
    data["outcomes"] = np.array(rows["outcomes"])
    return data


def states_of(data: dict[str, np.ndarray], rows: np.ndarray) -> LabelledDataset:
    """The chosen states' frames and robot states (the classifier reads no label)."""
    sample = LabelledDataset()
    sample.add_packed(
        data["packed"][rows],
        np.zeros((int(rows.sum()), 4)),
        states=data["states"][rows],
        tier="sim_expert",
        rollout_id=data["rollout"][rows],
    )
    return sample


def disagreements(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per pair, (draws, states) bool: does each draw of the cheaper label differ by > ε̃? The
    top tier's label is its first draw (an audit's)."""
    top, eps = data["expert"][0], EPSILON_TILDE
    return {
        "sim_crowd->sim_expert": np.stack([differ(c, top, eps) for c in data["crowd"]]),
        "analytical->sim_crowd": np.stack([differ(data["auto"], c, eps) for c in data["crowd"]]),
    }


def sent_down(q: np.ndarray, down: np.ndarray) -> dict:
    """Misses and false alarms (expected, from q) of sending the `down` states to the cheaper
    tier."""
    return {
        "share_sent_down": float(down.mean()),
        "miss": float(q[down].sum() / max(q.sum(), 1e-12)),
        "false_alarm": float((1 - q)[~down].sum() / max((1 - q).sum(), 1e-12)),
    }


def learnt(
    train_on: dict[str, np.ndarray],
    train_yes: np.ndarray,
    test_on: dict[str, np.ndarray],
    test_yes: np.ndarray,
    held_out: int,
) -> dict:
    """The difference model (frame_classifier, as the Router trains it) learnt from the first n
    roll-outs of `train_on` with one draw of labels each (an overlap sample), on the last
    `held_out` roll-outs of `test_on`, which it never saw; scored as the oracle is, by the
    second half of the draws. Two ways: the ranking (what a threshold chosen in hindsight could
    do), and the Router's own rule (a model trained without every HELD_OUT_EVERY-th roll-out,
    its threshold set to miss at most MISS_TARGET there, then applied to the test states), with
    the point quantile of the tuning states and with the 95%-confident bound (RunSpec's
    miss_confidence)."""
    rollouts = int(test_on["rollout"].max()) + 1
    test = test_on["rollout"] >= rollouts - held_out
    k = test_yes.shape[0] // 2
    q = test_yes[k:, test].mean(axis=0)
    out = {"held_out_rollouts": held_out, "states": int(test.sum())}
    out["oracle"] = oracle_curve(test_yes[:k, test].mean(axis=0), q)
    held_out_states = states_of(test_on, test)
    available = int(train_on["rollout"].max()) + 1
    if train_on is test_on:
        available -= held_out
    for n in OVERLAP_SIZES:
        if n > available:
            continue
        rows = train_on["rollout"] < n
        model = FrameClassifier(seed=n)
        model.fit(states_of(train_on, rows), train_yes[0, rows])
        ranked = oracle_curve(model.probabilities(held_out_states), q)
        tuning = rows & (train_on["rollout"] % HELD_OUT_EVERY == HELD_OUT_EVERY - 1)
        if not tuning.any():
            tuning = train_on["rollout"] == n - 1
        router = FrameClassifier(seed=n)
        router.fit(states_of(train_on, rows & ~tuning), train_yes[0, rows & ~tuning])
        p_tuning = router.probabilities(states_of(train_on, tuning))
        p = router.probabilities(held_out_states)
        for rule, confidence in (("router_rule", None), ("router_rule_confident", CONFIDENCE)):
            t = threshold_for_misses(p_tuning, train_yes[0, tuning], MISS_TARGET, confidence)
            ranked[rule] = {"threshold": t, **sent_down(q, p < t)}
        out[f"learnt from {n} roll-outs"] = ranked
        print(f"difference models from {n} roll-outs done", flush=True)
    return out


def load(args: argparse.Namespace, beta: float) -> tuple[dict[str, np.ndarray], dict]:
    """The roll-outs at this β and their labels: from the cache, else collected and cached."""
    settings = {k: v for k, v in vars(args).items() if k not in ("out", "held_out", "train_beta")}
    settings["beta"] = beta
    cache = CACHE / ("noise_floor-" + "-".join(f"{k}{v}" for k, v in settings.items()) + ".npz")
    if cache.is_file():
        return dict(np.load(cache)), settings
    data = collect(argparse.Namespace(**{**vars(args), "beta": beta}))
    cache.parent.mkdir(exist_ok=True)
    np.savez_compressed(cache, **data)
    return data, settings


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--demos", type=int, default=6, help="the BC policy's demonstrations")
    parser.add_argument("--rollouts", type=int, default=20, help="the policy's roll-outs")
    parser.add_argument("--beta", type=float, default=0.9, help="the expert's share of steps")
    parser.add_argument("--draws", type=int, default=8, help="sim_crowd label draws per frame")
    parser.add_argument("--expert-draws", type=int, default=4, help="sim_expert draws")
    parser.add_argument("--held-out", type=int, default=5, help="roll-outs the models never see")
    parser.add_argument(
        "--train-beta",
        type=float,
        help="the difference models learn from roll-outs at this β instead (1: the expert's "
        "own demonstrations, as a run's first round is its overlap sample)",
    )
    parser.add_argument("--out", type=Path, default=HERE / "noise_floor.json")
    args = parser.parse_args()
    t0 = time.time()
    data, settings = load(args, args.beta)
    yes = disagreements(data)
    train_on, train_yes = data, yes
    if args.train_beta is not None and args.train_beta != args.beta:
        train_on, _ = load(args, args.train_beta)
        train_yes = disagreements(train_on)
    top, eps = data["expert"][0], EPSILON_TILDE
    result = {
        "what": "SIMULATION: the floor per-label noise puts under a difference model's miss rate",
        "command": "experiments/online_routing/noise_floor.py " + " ".join(sys.argv[1:]),
        "machine": {k: v for k, v in machine().items() if k != "cpu_flags"},
        "settings": {
            **settings,
            "held_out": args.held_out,
            "train_beta": args.train_beta,
            "eps": eps,
        },  # fmt: skip
        "policy_outcomes": data["outcomes"].tolist(),
        "pairs": {name: pair_summary(d) for name, d in yes.items()},
        "noise_free_sim_crowd_differs_from_sim_expert": float(
            differ(data["clean"], top, eps).mean()
        ),
        "sim_expert_differs_from_itself": float(
            np.mean([differ(e, top, eps).mean() for e in data["expert"][1:]])
        ),
        "learnt": {
            name: learnt(train_on, train_yes[name], data, yes[name], args.held_out) for name in yes
        },
        "seconds": round(time.time() - t0),
    }
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
