"""Downloads: a run's dataset (JSON lines, NPZ or a LeRobot v3.0 tar, streamed) and a policy
version's weights."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import FileResponse, StreamingResponse

from backend.api.deps import AdminUser, DatabaseDep, FrameStoreDep
from backend.api.errors import responses
from backend.api.routers.labelling import frame_url
from backend.api.routers.runs import RunId
from backend.api.schemas import MAX_ID
from backend.db.datasets import DatasetQuery, jsonl_chunks, npz_chunks
from backend.db.errors import NotFound
from backend.db.lerobot import lerobot_members, tar_chunks
from backend.db.policies import get_policy_version
from backend.db.schemas import TierName

router = APIRouter(tags=["exports"])


@router.get(
    "/runs/{run_id}/dataset",
    response_class=StreamingResponse,
    summary="The run's labels with frames, streamed: JSON lines (one per label), NPZ, or a "
    "LeRobot v3.0 dataset as a tar (admin)",
    responses={
        200: {
            "description": "jsonl: {label_id, frame_id, rollout_id, t, tier, labeller, simulated, "
            "control, state, image_url, cost, created_at} per line; npz: arrays images "
            "(N x 250 x 250 x 3 uint8), controls (N x 4 float32), tiers, rollout_ids, t, "
            "label_ids, frame_ids; lerobot: a tar of a LeRobot v3.0 dataset (one episode per "
            "labelled roll-out: observation.image, observation.state, action = the label, tier, "
            "labeller, cost, policy_action per frame), loadable by lerobot's LeRobotDataset",
            "content": {
                "application/x-ndjson": {},
                "application/octet-stream": {},
                "application/x-tar": {},
            },
        },
        **responses(401, 403, 404, 422, 503),
    },
)
def get_dataset(
    run_id: RunId,
    user: AdminUser,
    db: DatabaseDep,
    store: FrameStoreDep,
    tier: Annotated[TierName | None, Query(description="one tier; all tiers when absent")] = None,
    format: Annotated[
        Literal["jsonl", "npz", "lerobot"], Query(description="jsonl, npz or lerobot")
    ] = "jsonl",
) -> StreamingResponse:
    query = DatasetQuery(db, run_id, tier)  # 404 for an unknown run, before streaming starts
    name = f"run{run_id}-{tier or 'all'}"
    if format == "lerobot":
        return StreamingResponse(
            tar_chunks(lerobot_members(query, store), top=f"{name}-lerobot"),
            media_type="application/x-tar",
            headers={
                "Content-Disposition": f'attachment; filename="{name}-lerobot.tar"',
                "X-Ladder-Rows": str(query.count),
            },
        )
    if format == "npz":
        return StreamingResponse(
            npz_chunks(query, store),
            media_type="application/octet-stream",
            headers={
                "Content-Disposition": f'attachment; filename="{name}.npz"',
                "X-Ladder-Rows": str(query.count),
            },
        )
    return StreamingResponse(
        jsonl_chunks(query, frame_url),
        media_type="application/x-ndjson",
        # A named .jsonl file when saved, not "dataset" without an extension.
        headers={
            "Content-Disposition": f'attachment; filename="{name}.jsonl"',
            "X-Ladder-Rows": str(query.count),
        },
    )


@router.get(
    "/runs/{run_id}/policies/{policy_version}",
    response_class=FileResponse,
    summary="A policy version's weights: a PyTorch state-dict file (admin)",
    responses={
        200: {"content": {"application/octet-stream": {}}, "description": "torch.load()-able"},
        **responses(401, 403, 404, 422, 503),
    },
)
def get_policy(
    run_id: RunId,
    policy_version: Annotated[int, Path(ge=0, le=MAX_ID)],
    request: Request,
    user: AdminUser,
    db: DatabaseDep,
) -> FileResponse:
    with db.session(write=False) as session:
        policy = get_policy_version(session, run_id, policy_version)
    path = request.app.state.policy_store.path(policy.blob_key)
    if not path.exists():
        raise NotFound(f"policy version {policy_version}'s file is missing from the store")
    return FileResponse(
        path,
        media_type="application/octet-stream",
        filename=f"run{run_id}-policy-v{policy_version}.pt",
        headers={"ETag": f'"{policy.blob_key}"'},
    )
