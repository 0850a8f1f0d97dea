"""The policy networks' shapes: each preset's architecture, and its saved form.

Apart from the networks (backend.learning.policy) so that the fast path (backend.learning.fastpath)
can read a shape without importing the networks, which call it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from enum import StrEnum
from typing import Any, ClassVar

from backend.sim.limits import IMAGE_SIZE


class Network(StrEnum):
    """The policy networks a run can train (the run setting `network`)."""

    KEYPOINT = "keypoint"
    PAPER = "paper"


DEFAULT_NETWORK = Network.KEYPOINT


def _check_positive_ints(arch: Any) -> None:
    for f in fields(arch):
        value = getattr(arch, f.name)
        if f.type in (bool, "bool"):
            if not isinstance(value, bool):
                raise ValueError(f"architecture {f.name} must be true or false, got {value!r}")
        elif not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"architecture {f.name} must be a positive integer, got {value!r}")


@dataclass(frozen=True)
class PaperArchitecture:
    """The paper's network's shape (it grid-searched these)."""

    conv_channels: int = 5
    kernel: int = 11
    hidden: int = 128
    stride: int = 1
    image_size: int = IMAGE_SIZE
    in_channels: int = 3

    network: ClassVar[Network] = Network.PAPER

    def __post_init__(self) -> None:
        _check_positive_ints(self)
        if self.kernel > self.image_size:
            raise ValueError(f"kernel {self.kernel} is larger than the image ({self.image_size})")
        if self.in_channels != 3:
            raise ValueError("in_channels must be 3 (the binarised RGB channels)")
        if self.image_size != IMAGE_SIZE:
            raise ValueError(f"image_size must be {IMAGE_SIZE} (limits.IMAGE_SIZE)")

    @property
    def conv_out(self) -> int:
        """Side of the conv layer's output (240 for the paper's network)."""
        return (self.image_size - self.kernel) // self.stride + 1

    @property
    def features(self) -> int:
        """Inputs of the first fully connected layer (5 * 240 * 240 = 288,000 by default)."""
        return self.conv_channels * self.conv_out**2


@dataclass(frozen=True)
class KeypointArchitecture:
    """The keypoint network's shape: trunk width, keypoints, head width, whether it reads state."""

    channels: int = 16  # the trunk's last two conv layers; the first has half
    keypoints: int = 16
    hidden: int = 128
    pool: int = 2  # the binarised frame is average-pooled by this factor first
    use_state: bool = True
    small_head: bool = True  # the last layer starts near zero: a new policy holds still
    # Independently initialised copies trained side by side; the policy acts by their median
    # (experiments/architecture: a median of 3 scored 1.45 against one network's 1.25 on
    # validation, at 1.6-2.3x the training time; not the default).
    members: int = 1
    # The frame also turned back by the table's angle about the table's centre, as 3 more input
    # channels: what stands on the table then keeps its place while the table turns, so the
    # table angle to turn to is one function of the scene (needs use_state: the angle).
    table_frame: bool = False
    # A glimpse of the scene around the goal in polar coordinates, angles measured from the
    # lane toward the arm's base (policy.lane_glimpse), read by circular convolutions over the
    # angle: which way round the nearest clear lane lies is then the same pattern in any scene.
    lane_glimpse: bool = False
    # The conv trunk's keypoints; without them (with lane_glimpse) the network reads the glimpse,
    # the goal's centre and the arm's state alone.
    image_keypoints: bool = True
    # The table's turn chosen among candidate turns (policy.TURN_CANDIDATES, every 10 degrees):
    # one small scorer, shared by all candidates, reads the clutter along the lane the arm would
    # reach down after each turn (the frame turned about the table's centre), and the turntable
    # control is the candidates' clipped turns weighted by the softmax of their scores; the head
    # reads that turn too (needs use_state and one member). The by-eye choice of a lane is this
    # shape of computation, so each frame teaches the scorer about 36 lanes, not one.
    turn_candidates: bool = False
    # Where the goal's pixels are from the gripper's, along the arm and across it (the arm's
    # rotation gives the axes; policy.goal_in_gripper), and how much of the goal is seen: the
    # reach's decision (go on, or hold: the goal is between the fingers) as two numbers instead
    # of a relation between keypoints (needs use_state). experiments/architecture, eleventh
    # pass: 1.74 against 1.54 without (5 seeds each, validation, the same demonstrations).
    gripper_goal: bool = True

    network: ClassVar[Network] = Network.KEYPOINT

    def __post_init__(self) -> None:
        _check_positive_ints(self)
        if not self.image_keypoints and not self.lane_glimpse:
            raise ValueError(
                "architecture image_keypoints false needs lane_glimpse (else no image)"
            )
        if self.turn_candidates and (not self.use_state or self.members != 1):
            raise ValueError("architecture turn_candidates needs use_state and members 1")
        if self.gripper_goal and not self.use_state:
            raise ValueError("architecture gripper_goal needs use_state (the arm's rotation)")
        if self.table_frame and not self.use_state:
            raise ValueError("architecture table_frame needs use_state (the table's angle)")
        if self.pool > 8:
            raise ValueError(f"architecture pool must be at most 8, got {self.pool}")
        if self.members > 16:
            raise ValueError(f"architecture members must be at most 16, got {self.members}")


Architecture = PaperArchitecture | KeypointArchitecture
_ARCHITECTURES: dict[Network, type] = {
    Network.PAPER: PaperArchitecture,
    Network.KEYPOINT: KeypointArchitecture,
}


def architecture_from_dict(data: dict[str, Any]) -> Architecture:
    """An architecture from its saved form: {"network": preset, ...its fields}."""
    data = dict(data)
    name = data.pop("network", Network.PAPER.value)  # format 1 files hold the paper's only
    try:
        cls = _ARCHITECTURES[Network(name)]
    except ValueError:
        known = ", ".join(n.value for n in Network)
        raise ValueError(f"unknown network {name!r}; this code knows {known}") from None
    unknown = set(data) - {f.name for f in fields(cls)}
    if unknown:
        raise ValueError(f"unknown {name} architecture settings: {', '.join(sorted(unknown))}")
    return cls(**data)


# What a keypoint file written before a setting existed was built with, where today's default
# differs.
_KEYPOINT_BEFORE = {"members": 1, "gripper_goal": False}


def saved_architecture(data: dict[str, Any]) -> Architecture:
    """A policy file's architecture: as architecture_from_dict, but a keypoint network saved
    before a setting existed (before ensembles: no "members") is the network it was."""
    if data.get("network") == Network.KEYPOINT.value:
        data = {**_KEYPOINT_BEFORE, **data}
    return architecture_from_dict(data)


def architecture_to_dict(architecture: Architecture) -> dict[str, Any]:
    return {"network": architecture.network.value, **asdict(architecture)}
