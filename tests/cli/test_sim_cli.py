"""`ladder sim`: render, rollout and evaluate as a user runs them, and one-line errors."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from backend.sim import limits
from backend.sim.scenes import TEST_SET
from backend.supervisors.evaluate import make_env

ROOT = Path(__file__).resolve().parents[2]
LADDER = ROOT / ".venv" / "bin" / "ladder"


def ladder(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(LADDER), "sim", *args], capture_output=True, text=True, cwd=ROOT, timeout=300
    )


def test_render_writes_the_envs_first_frame_for_the_seed(tmp_path):
    out = tmp_path / "frame.png"
    result = ladder("render", "--seed", "5", "--clutter", "3-3", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert "3 clutter objects" in result.stdout
    image = np.asarray(Image.open(out).convert("RGB"))
    env = make_env(clutter=(3, 3))
    obs, _ = env.reset(seed=5)
    assert np.array_equal(image, obs["image"])


def test_render_can_show_a_test_configuration(tmp_path):
    out = tmp_path / "test3.png"
    result = ladder("render", "--test", "3", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert f"{len(TEST_SET[3].clutter)} clutter objects" in result.stdout
    assert Image.open(out).size == (limits.IMAGE_SIZE, limits.IMAGE_SIZE)


def test_rollout_writes_a_looping_gif_a_person_can_watch(tmp_path):
    out = tmp_path / "rollout.gif"
    result = ladder("rollout", "--supervisor", "analytical", "--seed", "2", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert "outcome" in result.stdout
    gif = Image.open(out)
    assert gif.size == (2 * limits.IMAGE_SIZE, 2 * limits.IMAGE_SIZE)
    assert gif.info["loop"] == 0
    # 10 frames per second for all T + 1 frames (Pillow merges identical consecutive frames
    # into one longer frame, so count time rather than frames)
    durations, frames = [], []
    for i in range(gif.n_frames):
        gif.seek(i)
        durations.append(gif.info["duration"])
        frames.append(np.asarray(gif.convert("RGB")))
    assert sum(durations) == 100 * (limits.T + 1)
    assert gif.n_frames > limits.T // 2
    assert not np.array_equal(frames[0], frames[-1])  # the arm moved


def test_evaluate_prints_exactly_the_outcomes_and_score_as_json_with_progress_on_stderr():
    result = ladder(
        "evaluate", "--supervisor", "analytical", "--set", "random", "--clutter", "0-0",
        "--episodes", "3", "--seed", "4", "--json",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)
    assert set(data) == {"outcomes", "score"}
    assert len(data["outcomes"]) == 3 and all(o in (0, 1, 2) for o in data["outcomes"])
    assert data["score"] == pytest.approx(sum(data["outcomes"]) / 3)
    assert "evaluate" in result.stderr and "3/3" in result.stderr  # the tqdm bar


def test_evaluate_on_the_test_set_runs_its_configurations():
    result = ladder(
        "evaluate", "--supervisor", "analytical", "--set", "test", "--episodes", "2", "--json"
    )
    assert result.returncode == 0, result.stderr
    assert len(json.loads(result.stdout)["outcomes"]) == 2


@pytest.mark.parametrize(
    "args, message",
    [
        (["--supervisor", "oracle", "--set", "test"], "unknown supervisor 'oracle'"),
        (
            ["--supervisor", "analytical", "--set", "train"],
            "--set must be one of test, validation, random",
        ),
        (["--supervisor", "analytical", "--set", "random", "--clutter", "5-2"], "HI < LO"),
        (["--supervisor", "analytical", "--set", "random", "--clutter", "x"], "--clutter must be"),
        (["--supervisor", "analytical", "--set", "random", "--shapes", "all"], "--shapes"),
        (["--supervisor", "analytical", "--set", "test", "--clutter", "1-2"], "the test set"),
        (["--supervisor", "analytical", "--set", "test", "--episodes", "21"], "at most 20"),
    ],
)
def test_bad_evaluate_input_gets_one_line_and_exit_status_2(args, message):
    result = ladder("evaluate", *args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], result.stderr
    assert result.stdout == ""


def test_bad_render_and_rollout_input_gets_exit_status_2(tmp_path):
    bad_test = ladder("render", "--test", "20", "--out", str(tmp_path / "x.png"))
    assert bad_test.returncode == 2 and "0..19" in bad_test.stderr
    bad_clutter = ladder("render", "--clutter", "-1-3", "--out", str(tmp_path / "x.png"))
    assert bad_clutter.returncode == 2 and "--clutter" in bad_clutter.stderr
    bad_supervisor = ladder("rollout", "--supervisor", "nobody", "--out", str(tmp_path / "x.gif"))
    assert bad_supervisor.returncode == 2 and "unknown supervisor" in bad_supervisor.stderr
    assert not (tmp_path / "x.png").exists() and not (tmp_path / "x.gif").exists()
