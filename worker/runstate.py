"""An online run's hierarchical DAgger, rebuilt from the database and the data folder per job.

The loop itself is backend.learning.dagger.HierarchicalDAgger, the one implementation the
offline `ladder train` runs too, with the run's RunSpec (backend.db.runs.run_spec) as its
config: budget trimming, seeds and the untrained policy are the loop's and the spec's, not the
worker's. Between jobs the loop lives in three places: its JSON state in
run_loops.dagger_state, its policy as the run's newest policy version (a state-dict file in the
policy store), and its dataset as an .npz file in the content-addressed dataset store.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from backend.db.frames import BlobStore, FrameStore
from backend.db.models import Frame
from backend.db.models import Rollout as StoredRollout
from backend.db.online import round_rollouts
from backend.db.policies import get_policy_version, policy_store
from backend.db.rollouts import frames_of
from backend.learning.dagger import RoundPlan
from backend.learning.dataset import LabelledDataset
from backend.learning.policy import Policy
from backend.learning.rollouts import Rollout
from backend.learning.spec import RunSpec
from backend.settings import Settings
from backend.sim.config import SceneConfig
from backend.sim.scenes import TEST_SET


def evaluation_configs(spec: RunSpec) -> list[SceneConfig]:
    """The test-set configurations each policy version of the run is evaluated on."""
    return list(TEST_SET[: spec.eval_configs])


# --- files ----------------------------------------------------------------------------------------


def dataset_store(settings: Settings) -> BlobStore:
    return BlobStore(settings.data_dir / "datasets", suffix=".npz")


def frame_store(settings: Settings) -> FrameStore:
    return FrameStore(settings.frames_dir)


def policy_bytes(policy: Policy, version: int, extra: dict[str, Any] | None = None) -> bytes:
    """The policy file (Policy.save's format) as bytes, for the content-addressed policy store."""
    return policy.to_bytes(version=version, extra=extra)


def dataset_bytes(dataset: LabelledDataset) -> bytes:
    """The dataset file (LabelledDataset.save's format) as bytes, for the dataset store."""
    return dataset.to_bytes()


def load_policy(session: Any, settings: Settings, run_id: int, version: int) -> Policy:
    record = get_policy_version(session, run_id, version)
    return Policy.load(policy_store(settings.policies_dir).path(record.blob_key))


def load_dataset(settings: Settings, key: str | None) -> LabelledDataset:
    if key is None:
        return LabelledDataset()
    return LabelledDataset.load(dataset_store(settings).path(key))


def planned_rollouts(
    session: Any, run_id: int, plan: RoundPlan
) -> list[tuple[StoredRollout, list[Frame]]]:
    """(stored roll-out row, its frames in time order) for each of the round's planned
    roll-outs, in plan order; RuntimeError if one is not stored."""
    by_index = {r.plan_index: r for r in round_rollouts(session, run_id, plan.global_round)}
    out = []
    for spec in plan.rollouts:
        link = by_index.get(spec.rollout_id)
        if link is None:
            raise RuntimeError(
                f"roll-out {spec.rollout_id} of round {plan.global_round} is missing"
            )
        row = session.get(StoredRollout, link.rollout_id)
        out.append((row, frames_of(session, row.id)))
    return out


def stored_rollout(
    store: FrameStore,
    config: dict[str, Any] | None,
    seed: int | None,
    outcome: int | None,
    frames: list[Frame],
) -> Rollout:
    """A stored roll-out as the learning code's Rollout (frames decoded from their PNGs)."""
    images = np.stack([store.read_image(f.image_key) for f in frames])
    controls = np.asarray([f.policy_control for f in frames], dtype=np.float64)
    snapshots = [f.world_snapshot for f in frames]
    return Rollout(
        config=SceneConfig.from_dict(config) if config else None,  # type: ignore[arg-type]
        seed=int(seed or 0),
        frames=images,
        states=np.asarray([f.state for f in frames], dtype=np.float64),
        policy_controls=controls,
        executed_controls=controls,
        outcome=int(outcome or 0),
        snapshots=snapshots if all(s is not None for s in snapshots) else None,
    )
