"""`ladder train`: a tiny run end to end as a user runs it, and one-line errors for bad settings."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from backend.cli import main
from backend.learning.policy import PaperArchitecture, Policy, build_policy
from backend.learning.spec import RunSpec
from backend.supervisors.tiers import COST_PER_DEMO

HISTORY_KEYS = {"tier", "round", "demos", "labels", "loss", "cumulative_cost", "policy_version"}


def test_a_tiny_run_writes_the_policy_and_its_history(tmp_path):
    out = tmp_path / "run"
    command = [
        sys.executable,
        "-m",
        "backend",
        "train",
        "--tiers",
        "analytical:2,sim_crowd:1:0.5",
        "--strategy",
        "transfer_agree",
        "--epsilon",
        "0",
        "--rollouts-per-round",
        "1",
        "--min-iterations",
        "2",
        "--max-iterations",
        "2",
        "--batch-size",
        "16",
        "--clutter",
        "0-2",
        "--seed",
        "3",
        "--no-warm-start",
        "--out",
        str(out),
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # a tiny network runs faster on one thread
    done = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr
    history = json.loads((out / "history.json").read_text())
    rounds = history["rounds"]
    assert all(set(r) >= HISTORY_KEYS for r in rounds)
    assert [(r["tier"], r["round"], r["demos"], r["labels"]) for r in rounds] == [
        ("analytical", 1, 1, 100),
        ("analytical", 2, 1, 100),
        ("sim_crowd", 1, 1, 100),
    ]
    assert [r["policy_version"] for r in rounds] == [1, 2, 3]
    assert rounds[-1]["cumulative_cost"] == pytest.approx(2 * COST_PER_DEMO["analytical"] + 0.5)
    policy = Policy.load(out / "policy.pt")
    assert policy.version == 3
    assert "[sim_crowd round 1]" in done.stderr  # progress goes to stderr
    assert done.stdout == ""
    # The flags are the run specification's fields; what was not given is its default, the
    # same an online run gets from POST /runs.
    spec = RunSpec.model_validate(history["spec"])
    assert (spec.seed, spec.min_iterations, spec.warm_start, spec.name) == (3, 2, False, "run")
    defaults = RunSpec(name="run", tiers=[{"tier": "analytical", "demos": 1}])
    for name in ("network", "optimizer", "learning_rate", "epochs", "momentum", "hold_weight"):
        assert getattr(spec, name) == getattr(defaults, name)


def test_every_run_setting_is_a_flag_with_the_specs_default_in_its_help(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    shown = capsys.readouterr().out
    for name in RunSpec.model_fields:
        if name != "eval_configs":  # the worker's evaluation only
            assert "--" + name.replace("_", "-") in shown, name
    assert "--optimizer {adam,sgd}" in shown and "--network {keypoint,paper}" in shown
    assert "(default: adam)" in shown and "adam 0.001" in shown  # none: the optimizer's rate


def test_ladder_sim_evaluate_scores_a_trained_policy(tmp_path, capsys):
    torch.manual_seed(0)
    build_policy(PaperArchitecture(conv_channels=2, kernel=11, hidden=16, stride=8)).save(
        tmp_path / "policy.pt", version=4
    )
    for target in (tmp_path / "policy.pt", tmp_path):  # the file, or the folder train wrote
        argv = ["sim", "evaluate", "--supervisor", str(target), "--set", "test", "--episodes", "2"]
        assert main([*argv, "--json", "--no-progress"]) == 0
        result = json.loads(capsys.readouterr().out)
        assert len(result["outcomes"]) == 2 and 0 <= result["score"] <= 2
    assert (
        main(["sim", "evaluate", "--supervisor", str(tmp_path / "nope.pt"), "--set", "test"]) == 2
    )
    assert "no policy file" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--tiers", "foo:3"], "--tiers[0].tier: Input should be 'analytical'"),
        (["--tiers", "analytical:-1"], "--tiers[0].demos: Input should be greater than or equal"),
        (["--tiers", "analytical"], "expected tier:demos"),
        (["--tiers", "analytical:x"], "--tiers[0].demos: Input should be a valid integer"),
        (["--tiers", "crowd:3"], "labelled by people"),
        (["--tiers", "analytical:3", "--strategy", "greedy"], "--strategy: Input should be"),
        (["--tiers", "analytical:3", "--epsilon", "-0.5"], "--epsilon: Input should be"),
        (["--tiers", "analytical:3", "--clutter", "5-2"], "--clutter"),
        (["--tiers", "analytical:3", "--optimizer", "bogus"], "--optimizer: Input should be"),
        (["--tiers", "analytical:3", "--beta", "1.5"], "--beta"),
        (["--tiers", "analytical:3", "--seed", str(2**32)], "--seed"),
        (["--tiers", "analytical:3", "--min-iterations", "9", "--max-iterations", "3"], "max_it"),
        (["--tiers", "analytical:3", "--network", "resnet"], "--network"),
        (["--tiers", "analytical:3", "--supervisors", "{"], "expected JSON"),
    ],
)
def test_bad_settings_give_one_line_and_exit_status_2(tmp_path, capsys, flags, message):
    status = main(["train", *flags, "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert status == 2
    assert message in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "run" / "policy.pt").exists()


def test_every_bad_setting_is_named_at_once(tmp_path, capsys):
    flags = ["--tiers", "analytical:0", "--beta", "2", "--optimizer", "bogus", "--epochs", "-3"]
    assert main(["train", *flags, "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    for flag in ("--tiers[0].demos", "--beta", "--optimizer", "--epochs"):
        assert flag in err
