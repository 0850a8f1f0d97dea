"""Dataset export in the LeRobot v3.0 format, streamed: a run's labelled roll-outs as episodes.

One episode per labelling of a roll-out (one ledger entry: a whole roll-out labelled once by one
tier and, for a human tier, one person), its frames in step order. Per frame: `observation.image`
(the PNG exactly as Ladder stored it, embedded as the format's `image` feature: no lossy video
codec, so the frame the policy learns from is the frame that was labelled), `observation.state`
(rotation, extension, gripper, turntable), `action` (the label, physical units), and `tier`,
`labeller`, `cost`, `policy_action`, with `t`, `rollout_id`, `label_id` and `frame_id` to trace a
row back to Ladder. A roll-out labelled by two tiers is two episodes over the same frames. In a run
labelled per state (backend.learning.routing) a tier labels only the frames sent to it, so its
episode holds those frames: `t` gives their steps, `frame_index` counts the episode's own.

The layout is LeRobot's (its `LeRobotDataset` loads it; tests/api/test_dataset_lerobot.py proves
it): `meta/info.json`, `meta/stats.json`, `meta/tasks.parquet`, `meta/episodes/chunk-CCC/
file-FFF.parquet` (one row per episode with its stats), `data/chunk-CCC/file-FFF.parquet` (one
row group per episode). `meta/ladder.json` adds what the format has no field for (the run, the
snapshot, the units, which tiers are simulated).

Nothing grows with the run: rows are read a few episodes at a time, each data file is written in
memory up to DATA_FILE_MB and then handed out whole, episode metadata up to EPISODES_PER_FILE
rows, and the dataset-wide stats are running sums. Files come out as (path, bytes) members, which
`write_directory` saves and `tar_chunks` streams as a tar. The snapshot is the one DatasetQuery
takes (labels up to the largest id at the start, rejected labels left out).
"""

from __future__ import annotations

import io
import json
import tarfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from sqlalchemy import select

from backend.db.datasets import DatasetQuery, _Sink
from backend.db.frames import FrameStore
from backend.db.models import Frame, Label, Person, Run
from backend.sim.limits import CONTROL_NAMES, IMAGE_SIZE, STEP_BOUNDS, T
from backend.sim.world import DT_CONTROL
from backend.supervisors.tiers import SIMULATED_TIERS

CODEBASE_VERSION = "v3.0"
FPS = round(1 / DT_CONTROL)  # LeRobot's fps is an integer: 2 control steps per simulated second
assert abs(FPS * DT_CONTROL - 1) < 1e-9, "DT_CONTROL must divide a second for LeRobot's fps"
ROBOT_TYPE = "ladder_grasp_in_clutter"
TASK = "Grasp the yellow disc in the clutter on the turntable."
CHUNKS_SIZE = 1000  # files per chunk folder, LeRobot's default
DATA_FILE_MB = 32  # a data file is held in memory while written: this bounds the export's memory
EPISODES_PER_FILE = 1000  # rows of meta/episodes per file (a few kB each)
IMAGE_STATS_FRAMES = 10  # evenly spaced frames per episode whose pixels give the image stats
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's default quantiles (q01 ... q99)
ROWS_PER_QUERY = 2000  # labels per database round trip (whole episodes of at most T labels)

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"

_NAMES = list(CONTROL_NAMES)
_SCALAR = {"shape": [1], "names": None}
# info.json's features, in the order of the data files' columns (LeRobot's 5 default ones last).
FEATURES: dict[str, dict] = {
    "observation.image": {
        "dtype": "image",
        "shape": [IMAGE_SIZE, IMAGE_SIZE, 3],
        "names": ["height", "width", "channels"],
    },
    "observation.state": {"dtype": "float32", "shape": [4], "names": _NAMES},
    "action": {"dtype": "float32", "shape": [4], "names": _NAMES},
    "policy_action": {"dtype": "float32", "shape": [4], "names": _NAMES},
    "tier": {"dtype": "string", **_SCALAR},
    "labeller": {"dtype": "string", **_SCALAR},
    "cost": {"dtype": "float32", **_SCALAR},
    "t": {"dtype": "int64", **_SCALAR},
    "rollout_id": {"dtype": "int64", **_SCALAR},
    "label_id": {"dtype": "int64", **_SCALAR},
    "frame_id": {"dtype": "int64", **_SCALAR},
    "timestamp": {"dtype": "float32", **_SCALAR},
    "frame_index": {"dtype": "int64", **_SCALAR},
    "episode_index": {"dtype": "int64", **_SCALAR},
    "index": {"dtype": "int64", **_SCALAR},
    "task_index": {"dtype": "int64", **_SCALAR},
}
_STAT_FEATURES = [k for k, f in FEATURES.items() if f["dtype"] != "string"]
_STAT_NAMES = ("min", "max", "mean", "std", "count") + tuple(
    f"q{round(q * 100):02d}" for q in QUANTILES
)


def _arrow_type(feature: dict) -> pa.DataType:
    if feature["dtype"] == "image":  # the `datasets` Image storage: encoded bytes and a name
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    scalar = pa.string() if feature["dtype"] == "string" else pa.from_numpy_dtype(feature["dtype"])
    return pa.list_(scalar, feature["shape"][0]) if feature["shape"] != [1] else scalar


def _hf_feature(feature: dict) -> dict:
    """The `datasets` library's JSON for a feature (what it writes into a parquet's metadata)."""
    if feature["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": feature["dtype"], "_type": "Value"}
    if feature["shape"] == [1]:
        return value
    return {"feature": value, "length": feature["shape"][0], "_type": "List"}


DATA_SCHEMA = pa.schema(
    [(name, _arrow_type(f)) for name, f in FEATURES.items()],
    # `datasets` reads the features from here when a file is opened without them.
    metadata={
        "huggingface": json.dumps(
            {"info": {"features": {k: _hf_feature(f) for k, f in FEATURES.items()}}}
        )
    },
)


def _stat_type(feature: dict, stat: str) -> pa.DataType:
    if stat == "count":
        return pa.list_(pa.int64())
    if feature["dtype"] == "image":  # per channel, shape (3, 1, 1)
        return pa.list_(pa.list_(pa.list_(pa.float64())))
    integer = feature["dtype"] == "int64" and stat in ("min", "max")
    return pa.list_(pa.int64() if integer else pa.float64())


EPISODES_SCHEMA = pa.schema(
    [
        ("episode_index", pa.int64()),
        ("tasks", pa.list_(pa.string())),
        ("length", pa.int64()),
        ("data/chunk_index", pa.int64()),
        ("data/file_index", pa.int64()),
        ("dataset_from_index", pa.int64()),
        ("dataset_to_index", pa.int64()),
        *(
            (f"stats/{name}/{stat}", _stat_type(FEATURES[name], stat))
            for name in _STAT_FEATURES
            for stat in _STAT_NAMES
        ),
        ("meta/episodes/chunk_index", pa.int64()),
        ("meta/episodes/file_index", pa.int64()),
    ]
)


def file_position(n: int) -> tuple[int, int]:
    """(chunk index, file index) of the n-th file of a kind, CHUNKS_SIZE files per chunk."""
    return divmod(n, CHUNKS_SIZE)


@dataclass
class _Row:
    entry_id: int
    label_id: int
    frame_id: int
    rollout_id: int
    t: int
    tier: str
    labeller: str
    control: list[float]
    state: list[float]
    policy_control: list[float]
    image_key: str
    cost: float


def _episode_rows(query: DatasetQuery) -> Iterator[list[_Row]]:
    """The snapshot's labels, one list per episode (ledger entry), episodes in ledger order and
    each episode's labels in step order. Keyset pages over the entry id end at whole episodes, so
    an episode is never split however concurrent submissions interleaved their label ids."""
    last_entry = 0
    limit = ROWS_PER_QUERY
    while True:
        statement = query._filtered(  # the one filter (snapshot, tier, not rejected) of exports
            select(
                Label.ledger_entry_id,
                Label.id,
                Label.frame_id,
                Label.rollout_id,
                Frame.t,
                Label.tier,
                Person.username,
                Label.control,
                Frame.state,
                Frame.policy_control,
                Frame.image_key,
                Label.cost,
            )
            .join(Frame, Frame.id == Label.frame_id)
            .outerjoin(Person, Person.id == Label.person_id)
            .where(Label.ledger_entry_id > last_entry)
            .order_by(Label.ledger_entry_id, Frame.t, Label.id)
            .limit(limit)
        )
        with query.db.session(write=False) as session:
            batch = session.execute(statement).all()
        if not batch:
            return
        full = len(batch) == limit
        if full and batch[0][0] == batch[-1][0]:
            limit *= 2  # one episode longer than a page (never with T-step roll-outs): widen
            continue
        episodes: list[list[_Row]] = []
        for r in batch:
            if not episodes or episodes[-1][0].entry_id != r[0]:
                episodes.append([])
            episodes[-1].append(
                _Row(
                    entry_id=r[0],
                    label_id=r[1],
                    frame_id=r[2],
                    rollout_id=r[3],
                    t=r[4],
                    tier=r[5],
                    labeller=r[6] if r[6] is not None else r[5],
                    control=list(r[7]),
                    state=list(r[8]),
                    policy_control=list(r[9]),
                    image_key=r[10],
                    cost=float(r[11]),
                )
            )
        if full:  # the last episode may go on in the next page: read it again there, whole
            episodes.pop()
        yield from episodes
        last_entry = episodes[-1][0].entry_id


# ---- statistics, as LeRobot's compute_stats defines them ----


def _vector_stats(values: np.ndarray, integer: bool) -> dict[str, np.ndarray]:
    """min, max, mean, std, count and quantiles over axis 0 of an (n, d) array."""
    stats = {
        "min": values.min(axis=0),
        "max": values.max(axis=0),
        "mean": values.mean(axis=0, dtype=np.float64),
        "std": values.std(axis=0, dtype=np.float64),
        "count": np.array([len(values)]),
    }
    if not integer:
        stats["min"] = stats["min"].astype(np.float64)
        stats["max"] = stats["max"].astype(np.float64)
    for q, name in zip(QUANTILES, _STAT_NAMES[5:], strict=True):
        stats[name] = np.quantile(values.astype(np.float64), q, axis=0)
    return stats


def _image_stats(pngs: list[bytes]) -> dict[str, np.ndarray]:
    """Per-channel stats of the pixels in [0, 1], shape (3, 1, 1), from IMAGE_STATS_FRAMES
    evenly spaced frames; a 256-bin histogram per channel gives exact quantiles cheaply."""
    picks = np.unique(np.linspace(0, len(pngs) - 1, min(IMAGE_STATS_FRAMES, len(pngs))).round())
    hist = np.zeros((3, 256), dtype=np.int64)
    for i in picks.astype(int):
        image = cv2.imdecode(np.frombuffer(pngs[i], np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        for c in range(3):
            hist[c] += np.bincount(image[..., c].ravel(), minlength=256)
    levels = np.arange(256) / 255.0
    n = hist[0].sum()
    mean = hist @ levels / n
    var = hist @ (levels**2) / n - mean**2
    cdf = np.cumsum(hist, axis=1) / n
    stats = {
        "min": np.array([levels[np.flatnonzero(h)[0]] for h in hist]),
        "max": np.array([levels[np.flatnonzero(h)[-1]] for h in hist]),
        "mean": mean,
        "std": np.sqrt(np.maximum(var, 0.0)),
    }
    for q, name in zip(QUANTILES, _STAT_NAMES[5:], strict=True):
        stats[name] = np.array([levels[np.searchsorted(cdf[c], q)] for c in range(3)])
    out = {k: v.reshape(3, 1, 1) for k, v in stats.items()}
    out["count"] = np.array([len(picks)])
    return out


@dataclass
class _RunningStats:
    """Dataset-wide stats from episode stats, aggregated as LeRobot's aggregate_stats does
    (count-weighted means, pooled variance, count-weighted quantiles), in constant memory."""

    sums: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)

    def add(self, episode: dict[str, dict[str, np.ndarray]]) -> None:
        for name, s in episode.items():
            c = float(s["count"][0])
            weighted = {
                "count": s["count"].astype(np.int64),
                "min": s["min"],
                "max": s["max"],
                "mean": s["mean"] * c,
                "square": (s["std"] ** 2 + s["mean"] ** 2) * c,
                **{q: s[q] * c for q in _STAT_NAMES[5:]},
            }
            into = self.sums.get(name)
            if into is None:
                self.sums[name] = weighted
                continue
            into["min"] = np.minimum(into["min"], weighted["min"])
            into["max"] = np.maximum(into["max"], weighted["max"])
            for key in ("count", "mean", "square", *_STAT_NAMES[5:]):
                into[key] = into[key] + weighted[key]

    def result(self) -> dict[str, dict[str, list]]:
        out = {}
        for name, s in self.sums.items():
            c = float(s["count"][0])
            mean = s["mean"] / c
            out[name] = {
                "min": s["min"].tolist(),
                "max": s["max"].tolist(),
                "mean": mean.tolist(),
                "std": np.sqrt(np.maximum(s["square"] / c - mean**2, 0.0)).tolist(),
                "count": s["count"].tolist(),
                **{q: (s[q] / c).tolist() for q in _STAT_NAMES[5:]},
            }
        return out


# ---- the writer ----


class _ParquetFile:
    """One parquet file written into memory, row group by row group."""

    def __init__(self, schema: pa.Schema):
        self.buffer = pa.BufferOutputStream()
        self.writer = pq.ParquetWriter(self.buffer, schema, compression="snappy")
        self.rows = 0

    def write(self, table: pa.Table) -> None:
        self.writer.write_table(table)
        self.rows += table.num_rows

    def size(self) -> int:
        return self.buffer.tell()

    def close(self) -> bytes:
        self.writer.close()
        return self.buffer.getvalue().to_pybytes()


def lerobot_members(query: DatasetQuery, store: FrameStore) -> Iterator[tuple[str, bytes]]:
    """The dataset's files, as (path inside the dataset, bytes), in the order they are done."""
    with query.db.session(write=False) as session:
        run = session.get(Run, query.run_id)
        run_name = run.name if run is not None else ""
    stats = _RunningStats()
    data: _ParquetFile | None = None
    data_files = 0
    meta: list[dict] = []
    meta_files = 0
    episodes = frames = 0

    def flush_meta() -> tuple[str, bytes]:
        nonlocal meta, meta_files
        chunk, file = file_position(meta_files)
        table = pa.Table.from_pylist(meta, schema=EPISODES_SCHEMA)
        out = _ParquetFile(EPISODES_SCHEMA)
        out.write(table)
        meta, meta_files = [], meta_files + 1
        return EPISODES_PATH.format(chunk_index=chunk, file_index=file), out.close()

    for rows in _episode_rows(query):
        if data is not None and data.size() >= DATA_FILE_MB * 2**20:
            chunk, file = file_position(data_files)
            yield DATA_PATH.format(chunk_index=chunk, file_index=file), data.close()
            data, data_files = None, data_files + 1
        if data is None:
            data = _ParquetFile(DATA_SCHEMA)
        n = len(rows)
        pngs = [store.read(r.image_key) for r in rows]
        frame_index = np.arange(n, dtype=np.int64)
        columns = {
            "observation.image": [{"bytes": png, "path": f"frame-{r.frame_id}.png"}
                                  for png, r in zip(pngs, rows, strict=True)],
            "observation.state": np.array([r.state for r in rows], np.float32),
            "action": np.array([r.control for r in rows], np.float32),
            "policy_action": np.array([r.policy_control for r in rows], np.float32),
            "tier": [r.tier for r in rows],
            "labeller": [r.labeller for r in rows],
            "cost": np.array([r.cost for r in rows], np.float32),
            "t": np.array([r.t for r in rows], np.int64),
            "rollout_id": np.array([r.rollout_id for r in rows], np.int64),
            "label_id": np.array([r.label_id for r in rows], np.int64),
            "frame_id": np.array([r.frame_id for r in rows], np.int64),
            "timestamp": (frame_index / FPS).astype(np.float32),
            "frame_index": frame_index,
            "episode_index": np.full(n, episodes, np.int64),
            "index": frame_index + frames,
            "task_index": np.zeros(n, np.int64),
        }  # fmt: skip
        arrays = [
            pa.FixedSizeListArray.from_arrays(pa.array(v.ravel()), 4)
            if isinstance(v, np.ndarray) and v.ndim == 2
            else pa.array(v, type=DATA_SCHEMA.field(k).type)
            for k, v in columns.items()
        ]
        data.write(pa.Table.from_arrays(arrays, schema=DATA_SCHEMA))  # one row group

        episode_stats = {"observation.image": _image_stats(pngs)}
        for name in _STAT_FEATURES[1:]:
            values = columns[name]
            episode_stats[name] = _vector_stats(
                values if values.ndim == 2 else values[:, None], FEATURES[name]["dtype"] == "int64"
            )
        stats.add(episode_stats)
        meta_chunk, meta_file = file_position(meta_files)
        data_chunk, data_file = file_position(data_files)
        meta.append(
            {
                "episode_index": episodes,
                "tasks": [TASK],
                "length": n,
                "data/chunk_index": data_chunk,
                "data/file_index": data_file,
                "dataset_from_index": frames,
                "dataset_to_index": frames + n,
                **{
                    f"stats/{name}/{stat}": value.tolist()
                    for name, s in episode_stats.items()
                    for stat, value in s.items()
                },
                "meta/episodes/chunk_index": meta_chunk,
                "meta/episodes/file_index": meta_file,
            }
        )
        episodes, frames = episodes + 1, frames + n
        if len(meta) >= EPISODES_PER_FILE:
            yield flush_meta()

    # With no episode there are only info.json (and ladder.json), as in LeRobot's own new
    # dataset: no data, episodes, tasks or stats file (a parquet file without rows is one that
    # `datasets` refuses to open).
    if data is not None:
        chunk, file = file_position(data_files)
        yield DATA_PATH.format(chunk_index=chunk, file_index=file), data.close()
    if meta:
        yield flush_meta()
    if episodes:
        yield "meta/tasks.parquet", _tasks_parquet()
        yield "meta/stats.json", _json(stats.result())
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": ROBOT_TYPE,
        "total_episodes": episodes,
        "total_frames": frames,
        "total_tasks": 1 if episodes else 0,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": 200,  # LeRobot's default; this export has no video
        "fps": FPS,
        "splits": {"train": f"0:{episodes}"} if episodes else {},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": FEATURES,
    }
    yield "meta/info.json", _json(info)
    yield "meta/ladder.json", _json(_ladder_info(query, run_name, episodes, frames))


def _tasks_parquet() -> bytes:
    """meta/tasks.parquet as pandas writes it: the task text is the index, named "task"."""
    pandas = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "pandas_version": "2.2.0",
    }  # fmt: skip
    schema = pa.schema(
        [("task_index", pa.int64()), ("task", pa.string())],
        metadata={"pandas": json.dumps(pandas)},
    )
    out = _ParquetFile(schema)
    out.write(pa.table({"task_index": [0], "task": [TASK]}, schema=schema))
    return out.close()


def _ladder_info(query: DatasetQuery, run_name: str, episodes: int, frames: int) -> dict:
    return {
        "run_id": query.run_id,
        "run_name": run_name,
        "tier": query.tier,
        "exported_at": datetime.now(UTC).isoformat().replace("+00:00", "Z"),
        "snapshot_max_label_id": query.max_label_id,
        "episodes": episodes,
        "frames": frames,
        "episode": "one labelling of one roll-out by one tier (one ledger entry): the whole "
        "roll-out, or in a run labelled per state only the frames sent to that tier, `t` "
        "giving their steps; frames in step order; rejected labels left out",
        "simulated_tiers": sorted(SIMULATED_TIERS),
        "units": {
            "observation.state": "rotation rad, extension m, gripper m, turntable rad",
            "action": "the label: per-step deltas, rotation rad, extension m, gripper m, "
            "turntable rad",
            "policy_action": "the roll-out policy's own control at the frame, same units",
            "cost": "cost units per label (the run's tier cost)",
        },
        "step_bounds": STEP_BOUNDS.tolist(),
        "steps_per_rollout": T,
        "seconds_per_step": DT_CONTROL,
    }


def _json(value: object) -> bytes:
    return (json.dumps(value, indent=2) + "\n").encode()


def write_directory(members: Iterator[tuple[str, bytes]], out: Path) -> int:
    """Save the members under `out` (created; it must not exist or be empty). Returns bytes."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"{out} exists and is not an empty folder")
    total = 0
    for path, data in members:
        target = out / path
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)
        total += len(data)
    return total


def tar_chunks(members: Iterator[tuple[str, bytes]], top: str) -> Iterator[bytes]:
    """The members as an uncompressed tar under the folder `top` (parquet and PNG are
    compressed already), in chunks of bytes as each file is done."""
    sink = _Sink()
    now = datetime.now(UTC).timestamp()
    with tarfile.open(fileobj=sink, mode="w|", format=tarfile.PAX_FORMAT) as tar:
        for path, data in members:
            info = tarfile.TarInfo(f"{top}/{path}")
            info.size, info.mtime, info.mode = len(data), now, 0o644
            tar.addfile(info, io.BytesIO(data))
            yield sink.drain()
    yield sink.drain()
