"""Dataset export: a run's labels with their frames, streamed as JSON lines or as an NPZ file.

Nothing is loaded whole. Rows are read in keyset-paginated batches (label id order) below the
largest label id seen when the export starts, so a long download is a consistent snapshot while
labels keep arriving (labels are never updated or deleted). Rejected labels
(backend.db.reviews) are left out. The NPZ is a zip written on the fly
to a non-seekable sink (zipfile then uses data descriptors, and ZIP64 for the image member): each
array member is one pass over the rows, its .npy header written first from the known row count,
its data appended batch by batch, the bytes handed out as they are produced.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import datetime

import numpy as np
from sqlalchemy import Select, func, select

from backend.db.frames import FrameStore
from backend.db.models import Frame, Label, Person
from backend.db.reviews import not_rejected
from backend.db.runs import get_run
from backend.db.session import Database
from backend.sim.limits import CONTROL_NAMES, IMAGE_SIZE
from backend.supervisors.tiers import SIMULATED_TIERS, TIERS, validate_tier

BATCH_SIZE = 500


@dataclass(frozen=True)
class DatasetRow:
    label_id: int
    frame_id: int
    rollout_id: int
    t: int
    tier: str
    labeller: str  # the person's username, or the programmatic tier's name
    control: list[float]
    state: list[float]
    image_key: str
    cost: float
    created_at: datetime

    @property
    def simulated(self) -> bool:
        return self.tier in SIMULATED_TIERS


class DatasetQuery:
    """One export of a run (optionally one tier): its row count and its rows, at one snapshot."""

    def __init__(self, db: Database, run_id: int, tier: str | None = None):
        self.db = db
        self.run_id = run_id
        self.tier = validate_tier(tier) if tier is not None else None
        with db.session(write=False) as session:
            get_run(session, run_id)
            self.max_label_id = int(
                session.scalar(
                    select(func.coalesce(func.max(Label.id), 0)).where(Label.run_id == run_id)
                )
            )
            count = select(func.count()).select_from(Label)
            self.count = int(session.scalar(self._filtered(count)))

    def _filtered(self, query: Select) -> Select:
        # A label an admin rejected is in no export (it stays in the tables and the ledger).
        query = not_rejected(query)
        query = query.where(Label.run_id == self.run_id, Label.id <= self.max_label_id)
        if self.tier is not None:
            query = query.where(Label.tier == self.tier)
        return query

    def rows(self, batch_size: int = BATCH_SIZE) -> Iterator[DatasetRow]:
        last = 0
        while True:
            query = self._filtered(
                select(
                    Label.id,
                    Label.frame_id,
                    Label.rollout_id,
                    Frame.t,
                    Label.tier,
                    Person.username,
                    Label.control,
                    Frame.state,
                    Frame.image_key,
                    Label.cost,
                    Label.created_at,
                )
                .join(Frame, Frame.id == Label.frame_id)
                .outerjoin(Person, Person.id == Label.person_id)
                .where(Label.id > last)
                .order_by(Label.id)
                .limit(batch_size)
            )
            with self.db.session(write=False) as session:
                batch = session.execute(query).all()
            if not batch:
                return
            for r in batch:
                yield DatasetRow(
                    label_id=r[0],
                    frame_id=r[1],
                    rollout_id=r[2],
                    t=r[3],
                    tier=r[4],
                    labeller=r[5] if r[5] is not None else r[4],
                    control=list(r[6]),
                    state=list(r[7]),
                    image_key=r[8],
                    cost=float(r[9]),
                    created_at=r[10],
                )
            last = batch[-1][0]


def state_dict(state: list[float]) -> dict[str, float]:
    return dict(zip(CONTROL_NAMES, state, strict=True))


def jsonl_chunks(
    query: DatasetQuery, image_url: Callable[[int], str], rows_per_chunk: int = 200
) -> Iterator[bytes]:
    """JSON lines, one per label, in chunks of bytes."""
    lines: list[str] = []
    for row in query.rows():
        lines.append(
            json.dumps(
                {
                    "label_id": row.label_id,
                    "frame_id": row.frame_id,
                    "rollout_id": row.rollout_id,
                    "t": row.t,
                    "tier": row.tier,
                    "labeller": row.labeller,
                    "simulated": row.simulated,
                    "control": row.control,
                    "state": state_dict(row.state),
                    "image_url": image_url(row.frame_id),
                    "cost": row.cost,
                    "created_at": row.created_at.isoformat().replace("+00:00", "Z"),
                }
            )
        )
        if len(lines) >= rows_per_chunk:
            yield ("\n".join(lines) + "\n").encode()
            lines.clear()
    if lines:
        yield ("\n".join(lines) + "\n").encode()


class _Sink(io.RawIOBase):
    """A write-only, non-seekable buffer that hands its bytes out as they come."""

    def __init__(self) -> None:
        self._chunks: list[bytes] = []

    def writable(self) -> bool:
        return True

    def write(self, data: bytes) -> int:  # type: ignore[override]
        self._chunks.append(bytes(data))
        return len(data)

    def drain(self) -> bytes:
        data = b"".join(self._chunks)
        self._chunks.clear()
        return data


TIER_DTYPE = np.dtype(f"<U{max(len(t) for t in TIERS)}")


def npz_chunks(query: DatasetQuery, store: FrameStore, batch_size: int = 64) -> Iterator[bytes]:
    """An .npz (arrays images, controls, tiers, rollout_ids, t, label_ids, frame_ids) in chunks."""
    n = query.count
    members: list[
        tuple[str, np.dtype, tuple[int, ...], Callable[[list[DatasetRow]], np.ndarray]]
    ] = [
        (
            "images",
            np.dtype(np.uint8),
            (n, IMAGE_SIZE, IMAGE_SIZE, 3),
            lambda rows: _images(rows, store),
        ),
        (
            "controls",
            np.dtype(np.float32),
            (n, 4),
            lambda rows: np.array([r.control for r in rows], np.float32),
        ),
        ("tiers", TIER_DTYPE, (n,), lambda rows: np.array([r.tier for r in rows], TIER_DTYPE)),
        (
            "rollout_ids",
            np.dtype(np.int64),
            (n,),
            lambda rows: np.array([r.rollout_id for r in rows], np.int64),
        ),
        ("t", np.dtype(np.int64), (n,), lambda rows: np.array([r.t for r in rows], np.int64)),
        (
            "label_ids",
            np.dtype(np.int64),
            (n,),
            lambda rows: np.array([r.label_id for r in rows], np.int64),
        ),
        (
            "frame_ids",
            np.dtype(np.int64),
            (n,),
            lambda rows: np.array([r.frame_id for r in rows], np.int64),
        ),
    ]
    sink = _Sink()
    with zipfile.ZipFile(sink, mode="w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for name, dtype, shape, build in members:
            with zf.open(f"{name}.npy", mode="w", force_zip64=True) as member:
                np.lib.format.write_array_header_1_0(
                    member,
                    {
                        "descr": np.lib.format.dtype_to_descr(dtype),
                        "fortran_order": False,
                        "shape": shape,
                    },
                )
                written = 0
                for rows in _batches(query.rows(), batch_size):
                    array = build(rows)
                    member.write(np.ascontiguousarray(array, dtype=dtype).tobytes())
                    written += len(rows)
                    yield sink.drain()
                if written != n:  # cannot happen below a fixed max label id; refuse a corrupt file
                    raise RuntimeError(
                        f"dataset changed during export: {written} rows, expected {n}"
                    )
            yield sink.drain()
    yield sink.drain()


def _batches(rows: Iterator[DatasetRow], size: int) -> Iterator[list[DatasetRow]]:
    batch: list[DatasetRow] = []
    for row in rows:
        batch.append(row)
        if len(batch) >= size:
            yield batch
            batch = []
    if batch:
        yield batch


def _images(rows: list[DatasetRow], store: FrameStore) -> np.ndarray:
    out = np.empty((len(rows), IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
    previous_key, previous = None, None
    for i, row in enumerate(rows):
        if row.image_key != previous_key:  # consecutive labels often share a frame
            previous_key, previous = row.image_key, store.read_image(row.image_key)
        out[i] = previous
    return out
