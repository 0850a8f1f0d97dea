"""The LeRobot v3.0 export: GET /runs/{id}/dataset?format=lerobot (a tar) on SQLite and
PostgreSQL, `ladder dataset export` as a process, and the export loaded by lerobot's own
LeRobotDataset in a virtual environment of its own (tests/api/lerobot_venv.py)."""

from __future__ import annotations

import io
import json
import subprocess
import tarfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from api_support import REPO, labels_body
from lerobot_venv import LOAD_PREAMBLE, lerobot_python
from sqlalchemy import select

from backend.db import lerobot
from backend.db.labelling import record_programmatic_labels
from backend.db.models import Label, Person
from backend.db.reviews import review_label
from backend.sim.limits import T

LADDER = str(REPO / ".venv/bin/ladder")
CROWD_CONTROL = [0.1, -0.01, 0.0, 0.0]
AUTO_CONTROL = [0.01, 0.0, 0.0, 0.0]


def labelled_run(world, reviewer: int | None = None) -> dict:
    """A run with a crowd-labelled roll-out (by carla) and an analytical-labelled one."""
    run_id = world.run()
    crowd_rollout, crowd_frames = world.rollout(run_id, "crowd")
    auto_rollout, auto_frames = world.rollout(run_id, None, seed=1)
    with world.db.session() as session:
        record_programmatic_labels(
            session, run_id, auto_rollout, "analytical", [AUTO_CONTROL] * T, "auto"
        )
    crowd = world.user("crowd", "carla")
    a = world.client.post("/api/v1/assignments", headers=crowd).json()
    r = world.client.post(
        f"/api/v1/assignments/{a['assignment_id']}/labels",
        json=labels_body([f["frame_id"] for f in a["frames"]], CROWD_CONTROL),
        headers=crowd,
    )
    assert r.status_code == 201, r.text
    return {
        "run_id": run_id,
        "auto": (auto_rollout, auto_frames),
        "crowd": (crowd_rollout, crowd_frames),
    }


def export(world, run_id: int, dest: Path, query: str = "") -> Path:
    """GET the tar, check its headers and unpack it; the dataset's root folder."""
    admin = world.user("admin")
    url = f"/api/v1/runs/{run_id}/dataset?format=lerobot{query}"
    with world.client.stream("GET", url, headers=admin) as r:
        assert r.status_code == 200, r.read()
        assert r.headers["content-type"] == "application/x-tar"
        assert "-lerobot.tar" in r.headers["content-disposition"]
        body = b"".join(r.iter_bytes())
    with tarfile.open(fileobj=io.BytesIO(body)) as tar:
        names = tar.getnames()
        (top,) = {n.split("/")[0] for n in names}
        tar.extractall(dest, filter="data")
    return dest / top


def read(root: Path, path: str) -> list[dict]:
    return pq.read_table(root / path).to_pylist()


def test_each_labelled_rollout_is_one_episode_with_images_states_and_labels(world, tmp_path):
    built = labelled_run(world)
    root = export(world, built["run_id"], tmp_path)
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    assert files == [
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/info.json",
        "meta/ladder.json",
        "meta/stats.json",
        "meta/tasks.parquet",
    ]
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (2, 2 * T, 1)
    assert info["fps"] == 2 and info["splits"] == {"train": "0:2"}
    assert info["video_path"] is None
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    names = ["rotation", "extension", "gripper", "turntable"]
    assert info["features"]["observation.state"] == {
        "dtype": "float32", "shape": [4], "names": names
    }  # fmt: skip
    assert info["features"]["action"]["names"] == names
    assert info["features"]["observation.image"]["dtype"] == "image"
    assert info["features"]["tier"]["dtype"] == "string"

    episodes = read(root, "meta/episodes/chunk-000/file-000.parquet")
    assert [e["episode_index"] for e in episodes] == [0, 1]
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in episodes] == [
        (0, T),
        (T, 2 * T),
    ]
    assert all(e["length"] == T and e["tasks"] == [lerobot.TASK] for e in episodes)
    assert all((e["data/chunk_index"], e["data/file_index"]) == (0, 0) for e in episodes)
    assert episodes[0]["stats/action/mean"] == pytest.approx(AUTO_CONTROL)  # ledger order
    assert episodes[1]["stats/action/min"] == pytest.approx(CROWD_CONTROL)
    assert np.array(episodes[0]["stats/observation.image/mean"]).shape == (3, 1, 1)

    rows = read(root, "data/chunk-000/file-000.parquet")
    assert [r["index"] for r in rows] == list(range(2 * T))
    auto, crowd = rows[:T], rows[T:]
    assert {r["tier"] for r in auto} == {"analytical"} and {r["labeller"] for r in auto} == {
        "analytical"
    }
    assert {r["tier"] for r in crowd} == {"crowd"} and {r["labeller"] for r in crowd} == {"carla"}
    assert [r["frame_index"] for r in crowd] == list(range(T)) == [r["t"] for r in crowd]
    assert [r["frame_id"] for r in crowd] == built["crowd"][1]
    assert {r["rollout_id"] for r in crowd} == {built["crowd"][0]}
    assert crowd[5]["timestamp"] == pytest.approx(2.5)  # 0.5 simulated seconds per step
    assert crowd[0]["action"] == pytest.approx(CROWD_CONTROL)
    assert crowd[0]["cost"] == pytest.approx(0.001)
    assert {r["episode_index"] for r in crowd} == {1} and {r["task_index"] for r in rows} == {0}

    # The same frames, states and policy controls as the JSON-lines export and the frame files.
    admin = world.user("admin")
    lines = world.client.get(
        f"/api/v1/runs/{built['run_id']}/dataset?tier=crowd", headers=admin
    ).text.splitlines()
    by_frame = {json.loads(line)["frame_id"]: json.loads(line) for line in lines}
    for row in crowd[::17]:
        line = by_frame[row["frame_id"]]
        assert row["label_id"] == line["label_id"]
        assert row["observation.state"] == pytest.approx(list(line["state"].values()))
        png = world.client.get(line["image_url"], headers=admin).content
        assert row["observation.image"]["bytes"] == png
    assert all(len(r["policy_action"]) == 4 for r in crowd)

    stats = json.loads((root / "meta/stats.json").read_text())
    assert stats["action"]["count"] == [2 * T]
    assert stats["action"]["max"] == pytest.approx([0.1, 0.0, 0.0, 0.0])
    assert set(stats["action"]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50",
                                    "q90", "q99"}  # fmt: skip
    assert "tier" not in stats and np.array(stats["observation.image"]["std"]).shape == (3, 1, 1)
    assert read(root, "meta/tasks.parquet") == [{"task_index": 0, "task": lerobot.TASK}]
    ladder = json.loads((root / "meta/ladder.json").read_text())
    assert ladder["run_id"] == built["run_id"] and "sim_crowd" in ladder["simulated_tiers"]


def test_one_tier_only_and_rejected_labels_left_out(world, tmp_path):
    built = labelled_run(world)
    world.user("admin", "reviewer")
    with world.db.session() as session:
        admin_id = session.scalar(select(Person.id).where(Person.username == "reviewer"))
        rejected = session.scalar(
            select(Label.id).where(Label.tier == "crowd").order_by(Label.id).limit(1)
        )
        review_label(session, rejected, "rejected", admin_id)
    root = export(world, built["run_id"], tmp_path, "&tier=crowd")
    info = json.loads((root / "meta/info.json").read_text())
    assert (info["total_episodes"], info["total_frames"]) == (1, T - 1)
    rows = read(root, "data/chunk-000/file-000.parquet")
    assert rejected not in {r["label_id"] for r in rows}
    assert [r["frame_index"] for r in rows] == list(range(T - 1))  # contiguous, as LeRobot wants


def test_a_run_without_labels_exports_an_empty_but_valid_dataset(world, tmp_path):
    run_id = world.run()
    world.rollout(run_id, "crowd")  # frames, but nobody has labelled them
    root = export(world, run_id, tmp_path)
    # As LeRobot's own new dataset: info.json with no episodes, no data or episodes file yet.
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    assert files == ["meta/info.json", "meta/ladder.json"]
    info = json.loads((root / "meta/info.json").read_text())
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (0, 0, 0)
    assert info["splits"] == {} and list(info["features"]) == lerobot.DATA_SCHEMA.names


def test_bad_format_tier_or_run_is_refused_before_anything_streams(world):
    admin = world.user("admin")
    run_id = world.run()
    r = world.client.get(f"/api/v1/runs/{run_id}/dataset?format=lerobotx", headers=admin)
    assert r.status_code == 422 and "format" in json.dumps(r.json()["detail"])
    r = world.client.get(f"/api/v1/runs/{run_id}/dataset?format=lerobot&tier=x", headers=admin)
    assert r.status_code == 422 and "tier" in json.dumps(r.json()["detail"])
    r = world.client.get("/api/v1/runs/424242/dataset?format=lerobot", headers=admin)
    assert r.status_code == 404 and "424242" in r.json()["detail"]
    crowd = world.user("crowd")
    r = world.client.get(f"/api/v1/runs/{run_id}/dataset?format=lerobot", headers=crowd)
    assert r.status_code == 403


def test_large_exports_split_into_files_with_matching_episode_indices(world, tmp_path, monkeypatch):
    # Every episode its own data file and episodes file: the streaming bound at its smallest.
    monkeypatch.setattr(lerobot, "DATA_FILE_MB", 0)
    monkeypatch.setattr(lerobot, "EPISODES_PER_FILE", 1)
    monkeypatch.setattr(lerobot, "ROWS_PER_QUERY", 150)  # pages that end inside an episode
    built = labelled_run(world)
    root = export(world, built["run_id"], tmp_path)
    assert sorted(p.name for p in (root / "data/chunk-000").iterdir()) == [
        "file-000.parquet",
        "file-001.parquet",
    ]
    for i in range(2):
        (episode,) = read(root, f"meta/episodes/chunk-000/file-{i:03d}.parquet")
        assert episode["episode_index"] == i
        assert (episode["data/file_index"], episode["meta/episodes/file_index"]) == (i, i)
        rows = read(root, f"data/chunk-000/file-{i:03d}.parquet")
        assert len(rows) == T and {r["episode_index"] for r in rows} == {i}
        assert rows[0]["index"] == episode["dataset_from_index"]


# --- the command line, as a user runs it --------------------------------------------------


def _cli(settings, *args: str) -> subprocess.CompletedProcess:
    env = {
        "PATH": "/usr/bin:/bin",
        "LADDER_DATA_DIR": str(settings.data_dir),
        "DATABASE_URL": settings.database_url,
    }
    return subprocess.run(
        [LADDER, "dataset", "export", *args], env=env, capture_output=True, text=True, timeout=300
    )


@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)
def test_the_cli_writes_the_same_dataset_folder_and_refuses_bad_input_in_one_line(
    world, settings, tmp_path
):
    built = labelled_run(world)
    run = str(built["run_id"])
    out = tmp_path / "ds"
    done = _cli(settings, "--run", run, "--format", "lerobot", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert "200 labels" in done.stderr
    info = json.loads((out / "meta/info.json").read_text())
    assert (info["total_episodes"], info["total_frames"]) == (2, 2 * T)
    assert len(read(out, "data/chunk-000/file-000.parquet")) == 2 * T
    assert not list(tmp_path.glob(".ds.partial-*"))

    jsonl = tmp_path / "run.jsonl"
    done = _cli(settings, "--run", run, "--out", str(jsonl), "--tier", "crowd")
    assert done.returncode == 0, done.stderr
    assert len(jsonl.read_text().splitlines()) == T

    for args, words in [
        (["--run", run, "--format", "parquet", "--out", str(tmp_path / "x")], "--format"),
        (["--run", "424242", "--format", "lerobot", "--out", str(tmp_path / "y")], "424242"),
        (["--run", "one", "--format", "lerobot", "--out", str(tmp_path / "z")], "--run"),
        (["--run", run, "--format", "lerobot", "--out", str(out)], "not an empty folder"),
        (["--run", run, "--tier", "boss", "--format", "lerobot", "--out", str(tmp_path / "w")],
         "tier"),
    ]:  # fmt: skip
        refused = _cli(settings, *args)
        assert refused.returncode == 2, (args, refused.stderr)
        assert len(refused.stderr.strip().splitlines()) == 1 and words in refused.stderr, args
    assert not (tmp_path / "y").exists() and not (tmp_path / "w").exists()


# --- loaded by lerobot itself -----------------------------------------------------------------

LOAD_SCRIPT = (
    LOAD_PREAMBLE
    + """
import json, sys
import pyarrow.parquet as pq
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.datasets.utils import DEFAULT_FEATURES

root, empty, ref_root = sys.argv[1:4]
ds = LeRobotDataset("ladder/export", root=root)
item = ds[150]
batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=64)))

# LeRobot's own writer, given the export's features, writes the same files: a new dataset (what
# an export without labels is) and then one episode made of the export's first frames.
features = {k: dict(v) for k, v in ds.meta.features.items() if k not in DEFAULT_FEATURES}
ref = LeRobotDataset.create("ladder/ref", fps=ds.fps, root=ref_root, features=features,
                            robot_type=ds.meta.robot_type, use_videos=False)
def info(path):
    with open(path + "/meta/info.json") as f:
        return json.load(f)
new, ours_empty, ours = info(ref_root), info(empty), info(root)
for i in range(3):
    it, frame = ds[i], {"task": ds[i]["task"]}
    for k, ft in features.items():
        v = it[k]
        if ft["dtype"] == "image":
            v = (v.permute(1, 2, 0).numpy() * 255).round().astype("uint8")
        elif ft["dtype"] != "string":
            v = v.numpy().reshape(ft["shape"])
        frame[k] = v
    ref.add_frame(frame)
ref.save_episode()
ref.finalize()
def schema(path):
    s = pq.read_schema(path)
    hf = json.loads((s.metadata or {}).get(b"huggingface", b"{}")).get("info", {}).get("features")
    return [f"{f.name}: {f.type}" for f in s.remove_metadata()], hf
data, episodes = "data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet"
print(json.dumps({
    "len": len(ds), "episodes": ds.num_episodes, "fps": ds.fps,
    "image": list(item["observation.image"].shape),
    "image_max": float(item["observation.image"].max()),
    "action": item["action"].tolist(),
    "tier": item["tier"], "labeller": item["labeller"], "cost": float(item["cost"]),
    "task": item["task"], "episode_index": int(item["episode_index"]),
    "frame_index": int(item["frame_index"]),
    "batch_action": list(batch["action"].shape),
    "batch_image": list(batch["observation.image"].shape),
    "stats_action_mean": ds.meta.stats["action"]["mean"].tolist(),
    "empty_differs": sorted(k for k in new.keys() | ours_empty.keys()
                            if new.get(k) != ours_empty.get(k)),
    "info_differs": sorted(k for k in new.keys() | ours.keys() if new.get(k) != ours.get(k)),
    "data_schema_same": schema(f"{ref_root}/{data}") == schema(f"{root}/{data}"),
    "episodes_schema_same": schema(f"{ref_root}/{episodes}")[0] == schema(f"{root}/{episodes}")[0],
    "ref_data_schema": schema(f"{ref_root}/{data}"), "our_data_schema": schema(f"{root}/{data}"),
}))
"""
)


@pytest.mark.slow
@pytest.mark.timeout(2400)  # the first run builds the venv: minutes of pip on a busy machine
@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)
def test_lerobots_own_lerobotdataset_loads_the_export(world, tmp_path, monkeypatch):
    python, why = lerobot_python()
    if python is None:
        pytest.skip(f"lerobot is not available: {why}")
    built = labelled_run(world)
    root = export(world, built["run_id"], tmp_path / "full")
    empty = export(world, world.run(), tmp_path / "empty")
    done = subprocess.run(
        [str(python), "-c", LOAD_SCRIPT, str(root), str(empty), str(tmp_path / "ref")],
        capture_output=True,
        text=True,
        timeout=600,
        env={"PATH": "/usr/bin:/bin", "HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf")},
    )
    assert done.returncode == 0, done.stderr[-3000:]
    got = json.loads(done.stdout.strip().splitlines()[-1])
    assert (got["len"], got["episodes"], got["fps"]) == (2 * T, 2, 2)
    assert got["image"] == [3, 250, 250] and 0.0 < got["image_max"] <= 1.0  # C, H, W in [0, 1]
    assert got["action"] == pytest.approx(CROWD_CONTROL)
    assert (got["tier"], got["labeller"], got["cost"]) == ("crowd", "carla", pytest.approx(0.001))
    assert (got["episode_index"], got["frame_index"]) == (1, 50)
    assert got["task"] == lerobot.TASK
    assert got["batch_action"] == [64, 4] and got["batch_image"] == [64, 3, 250, 250]
    assert got["stats_action_mean"] == pytest.approx(
        list((np.array(AUTO_CONTROL) + np.array(CROWD_CONTROL)) / 2), abs=1e-7
    )
    # The same info.json as LeRobot writes (but the smaller data-file size that bounds memory,
    # and the counts), and the same columns and types in the data and episodes files.
    assert got["empty_differs"] == ["data_files_size_in_mb"]
    assert got["info_differs"] == [
        "data_files_size_in_mb", "splits", "total_episodes", "total_frames", "total_tasks"
    ]  # fmt: skip
    assert got["data_schema_same"], (got["ref_data_schema"], got["our_data_schema"])
    assert got["episodes_schema_same"]
