"""The policy networks: a frame (and the arm's state) in, a normalised control in [-1, 1] out.

Two networks, each a named preset (the run setting `network`):

- `keypoint` (the default, chosen by the architecture search in experiments/architecture): a
  small conv trunk on the binarised frame, average-pooled to half size, ending in spatial-softmax
  keypoints (the expected image position of each learned feature map, Levine et al. 2016), the
  arm's state beside them ([rotation, extension, gripper] scaled, sin and cos of the table),
  the goal's offset from the gripper measured from both's pixels (`gripper_goal`, the default
  since the eleventh pass), an MLP head and tanh.
- `paper` (Laskey et al. 2016): one conv layer of 5 channels, 11x11, stride 1, on the three
  binarised colour channels of the 250x250 frame (-> 5x240x240), ReLU, fully connected to 128,
  ReLU, linear to the 4 controls, tanh. Kept for the faithful reproduction; it sees only the
  frame. `backend.learning.fastpath` computes the same function faster on CPUs with bf16
  matrix kernels; tests check the two agree.

Outputs are normalised controls; limits.denormalise_action turns them into physical controls.
A policy file records its preset and shape, so `Policy.load` rebuilds the right network.
"""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from backend.learning import preprocess
from backend.learning.architecture import (
    DEFAULT_NETWORK,
    Architecture,
    KeypointArchitecture,
    Network,
    PaperArchitecture,
    architecture_from_dict,
    architecture_to_dict,
    saved_architecture,
)
from backend.sim import camera, limits, robot
from backend.sim.limits import STEP_BOUNDS, denormalise_action
from backend.supervisors.base import Observation

FORMAT = "ladder-policy"
FORMAT_VERSION = 2  # 2: the architecture names its preset; 1 (paper only) is still read
N_CONTROLS = 4


def device() -> torch.device:
    """CUDA when present, else CPU: where policies are trained and run by default."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def build_policy(
    network: Network | str | Architecture = DEFAULT_NETWORK, **settings: Any
) -> Policy:
    """A freshly initialised policy: a preset's name (with shape settings) or an architecture."""
    if isinstance(network, PaperArchitecture | KeypointArchitecture):
        architecture = network
    else:
        architecture = architecture_from_dict({"network": str(network), **settings})
    cls = PaperPolicy if isinstance(architecture, PaperArchitecture) else KeypointPolicy
    return cls(architecture)


class Policy(nn.Module):
    """Frames (and states) in, normalised controls in [-1, 1] out. Build one by build_policy.

    Each network defines forward(x, state): (N, 3, 250, 250) binarised 0/1 input and (N, 5)
    state features (preprocess.state_features; None for a network that does not read them)
    -> (N, 4) normalised controls.
    """

    architecture: Architecture

    @property
    def uses_state(self) -> bool:
        """Whether the network reads the robot's state beside the frame."""
        return False

    @property
    def network(self) -> Network:
        return self.architecture.network

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def _state_input(self, states: np.ndarray | None, n: int) -> torch.Tensor | None:
        if not self.uses_state:
            return None
        if states is None:
            raise ValueError(f"the {self.network} network reads the robot's state: pass states")
        feats = preprocess.state_features(np.asarray(states).reshape(-1, 4))
        if len(feats) != n:
            raise ValueError(f"{n} frames need {n} states, got {len(feats)}")
        return feats.to(self.device)

    # -- acting --------------------------------------------------------------------------------

    @torch.no_grad()
    def act_batch(self, frames: np.ndarray, states: np.ndarray | None = None) -> np.ndarray:
        """(N, 250, 250, 3) uint8 frames and (N, 4) states -> (N, 4) physical controls."""
        frames = np.asarray(frames)
        if frames.ndim != 4:
            raise ValueError(f"frames must be (N, 250, 250, 3) uint8, got shape {frames.shape}")
        out = self.act_normalised(frames, states)
        return denormalise_action(out.double().cpu().numpy())

    def act_normalised(self, frames: np.ndarray, states: np.ndarray | None) -> torch.Tensor:
        """(N, 250, 250, 3) uint8 frames and their states -> (N, 4) normalised controls."""
        x = preprocess.frames_to_tensor(frames).to(self.device)
        return self(x, self._state_input(states, len(frames)))

    def act(self, frame: np.ndarray, state: np.ndarray | None = None) -> np.ndarray:
        """One (250, 250, 3) uint8 frame and its state -> one physical control [dθ, dr, dg, dφ]."""
        frame = np.asarray(frame)
        if frame.ndim != 3:
            raise ValueError(f"frame must be (250, 250, 3) uint8, got shape {frame.shape}")
        return self.act_batch(frame[None], None if state is None else np.asarray(state)[None])[0]

    # -- persistence ---------------------------------------------------------------------------

    def to_bytes(self, *, version: int, extra: dict[str, Any] | None = None) -> bytes:
        """The policy file's bytes: the state dict with its metadata (architecture, bounds,
        version), as save() writes them and load() reads them."""
        if not isinstance(version, int) or isinstance(version, bool) or version < 0:
            raise ValueError(f"policy version must be a non-negative integer, got {version!r}")
        payload = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "architecture": architecture_to_dict(self.architecture),
            "step_bounds": [float(b) for b in STEP_BOUNDS],
            "version": version,
            "extra": dict(extra or {}),
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
        }
        buffer = io.BytesIO()
        torch.save(payload, buffer)
        return buffer.getvalue()

    def save(self, path: str | Path, *, version: int, extra: dict[str, Any] | None = None) -> Path:
        """Write the policy file (to_bytes()) to `path`."""
        data = self.to_bytes(version=version, extra=extra)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(data)
        tmp.replace(path)  # readers never see a half-written policy
        return path

    @staticmethod
    def load(path: str | Path, map_location: str | torch.device | None = None) -> Policy:
        """Read a policy written by save(), of whichever network; metadata on `policy.metadata`.

        map_location None means CPU (the default everywhere); pass policy.device() for CUDA.
        """
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"no policy file at {path}")
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # a truncated or foreign file: say so in one line
            raise ValueError(f"{path} is not a readable policy file: {exc}") from exc
        if not isinstance(payload, dict) or payload.get("format") != FORMAT:
            raise ValueError(f"{path} is not a Ladder policy file")
        if payload.get("format_version") not in (1, FORMAT_VERSION):
            raise ValueError(
                f"{path} has policy format version {payload.get('format_version')}, "
                f"this code reads versions 1 and {FORMAT_VERSION}"
            )
        bounds = np.asarray(payload["step_bounds"], dtype=np.float64)
        if bounds.shape != STEP_BOUNDS.shape or not np.allclose(bounds, STEP_BOUNDS):
            raise ValueError(
                f"{path} was trained with step bounds {bounds.tolist()}, "
                f"which differ from limits.STEP_BOUNDS {STEP_BOUNDS.tolist()}"
            )
        try:
            policy = build_policy(saved_architecture(payload["architecture"]))
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
        policy.load_state_dict(payload["state_dict"])
        policy.metadata = {
            k: payload[k] for k in ("version", "extra", "architecture", "step_bounds")
        }
        policy.metadata["format_version"] = payload["format_version"]
        policy.eval()
        return policy.to(torch.device("cpu") if map_location is None else map_location)

    @property
    def version(self) -> int | None:
        """The version saved with this policy, None for a policy not loaded from a file."""
        return getattr(self, "metadata", {}).get("version")


class PaperPolicy(Policy):
    """The paper's network: binarised frame -> conv -> ReLU -> FC -> ReLU -> FC -> tanh."""

    def __init__(self, architecture: PaperArchitecture | None = None) -> None:
        super().__init__()
        self.architecture = architecture or PaperArchitecture()
        a = self.architecture
        self.conv = nn.Conv2d(a.in_channels, a.conv_channels, a.kernel, stride=a.stride)
        self.fc1 = nn.Linear(a.features, a.hidden)
        self.fc2 = nn.Linear(a.hidden, N_CONTROLS)

    def __getstate__(self) -> dict[str, Any]:
        # The fast path's cached bf16/oneDNN weights are derived data (and oneDNN tensors do
        # not pickle): leave them out when the policy is sent to another process or copied.
        state = self.__dict__.copy()
        state.pop("_fast_inference", None)
        return state

    def forward(self, x: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """(N, 3, 250, 250) binarised 0/1 input (any float dtype) -> (N, 4); state is unused."""
        h = torch.relu(self.conv(x))
        h = torch.relu(self.fc1(h.flatten(1)))
        return torch.tanh(self.fc2(h))

    def act_normalised(self, frames: np.ndarray, states: np.ndarray | None) -> torch.Tensor:
        if self.device.type != "cpu":
            return super().act_normalised(frames, states)
        from backend.learning.fastpath import fast_act

        # One frame by background subtraction, several by one batched product (where the
        # fast path runs on this CPU; the portable float32 module otherwise).
        return fast_act(self, frames)


def grid_coordinates(xy: np.ndarray) -> np.ndarray:
    """World points (..., 2) -> affine_grid's normalised image coordinates (x right, y down,
    -1 and 1 at the image's outer edges; one unit is half the view)."""
    return (2 * camera.world_to_pixel(xy) + 1) / limits.IMAGE_SIZE - 1


_TABLE_CENTRE_X, _TABLE_CENTRE_Y = (float(v) for v in grid_coordinates(np.zeros(2)))


def table_frame_view(x: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """The (N, C, s, s) input turned back by each frame's table angle about the table's centre.

    state: (N, 5) preprocess.state_features (sin and cos of the angle last). A point on the table
    at world angle ψ is seen at ψ + φ; the view shows it at ψ, where it is at φ = 0 (the arm is
    turned back too, but its own state is an input beside the image).
    """
    sin, cos = state[:, 3].to(x.dtype), state[:, 4].to(x.dtype)
    cx, cy = _TABLE_CENTRE_X, _TABLE_CENTRE_Y
    # Output pixel p samples the input at c + R(φ)(p - c), written in image coordinates (y down:
    # a world rotation by φ is a rotation by -φ there).
    theta = torch.stack(
        [
            torch.stack([cos, sin, cx - cos * cx - sin * cy], dim=1),
            torch.stack([-sin, cos, cy + sin * cx - cos * cy], dim=1),
        ],
        dim=1,
    )
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


# The lane glimpse: GLIMPSE_ANGLES directions all round the goal, GLIMPSE_RADII distances out to
# past the table's far side, in normalised image units (1 = half the view, 0.38 m).
GLIMPSE_ANGLES, GLIMPSE_RADII, GLIMPSE_CHANNELS = 32, 16, 8
_GLIMPSE_R = torch.linspace(0.05, 0.62, GLIMPSE_RADII) / (camera.VIEW_SIZE / 2)
_GLIMPSE_THETA = torch.arange(GLIMPSE_ANGLES) * (2 * math.pi / GLIMPSE_ANGLES)
_BASE = torch.tensor(grid_coordinates(np.array(limits.ARM_BASE)), dtype=torch.float32)


def colour_masks(x: torch.Tensor) -> torch.Tensor:
    """(N, 3, s, s) binarised (or pooled) RGB -> (N, 4, s, s): clutter, goal, arm, wall.

    The renderer's colours binarise to distinct codes (render.py): clutter 100, goal 110,
    the arm's shaft 010 and gripper 011, the wall 111.
    """
    r, g, b = x[:, 0], x[:, 1], x[:, 2]
    return torch.stack([r * (1 - g) * (1 - b), r * g * (1 - b), (1 - r) * g, r * g * b], dim=1)


def _centroid(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, s, s) soft mask -> its (N, 2) centroid in affine_grid's coordinates (the image's
    centre where it is empty), and its mass."""
    _, h, w = mask.shape
    mass = mask.sum(dim=(1, 2))
    xs = (2 * torch.arange(w, dtype=mask.dtype) + 1) / w - 1
    ys = (2 * torch.arange(h, dtype=mask.dtype) + 1) / h - 1
    m = mass.clamp_min(1e-6)
    return torch.stack([(mask.sum(1) @ xs) / m, (mask.sum(2) @ ys) / m], dim=1), mass


def goal_centre(masks: torch.Tensor) -> torch.Tensor:
    """(N, 2) centroid of the goal's pixels of colour_masks(x), in affine_grid's coordinates
    (the image's centre where none is seen)."""
    # Pooled blends of red and green neighbours read as a little goal: count only goal blocks.
    return _centroid((masks[:, 1] - 0.5).clamp_min(0))[0]


def lane_glimpse(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The scene around the goal in polar coordinates, and the goal's centre.

    x: (N, 3, s, s) binarised or pooled frame. The goal's centre is its pixels' centroid (the
    image's centre where none is seen), in affine_grid's normalised coordinates (goals are
    0.025-0.035 m in radius; the first ring is at 0.05 m). Angle 0 points from it toward the
    arm's base, so the lane the arm would reach along now is angle 0 and a turn of the table
    moves clutter across the angles. Returns (N, 1, angles, radii), the clutter mask
    (colour_masks) sampled there, and the (N, 2) centre: what blocks a lane is clutter.
    """
    masks = colour_masks(x)
    centre = goal_centre(masks)
    toward = _BASE.to(x.dtype) - centre
    e = toward / toward.norm(dim=1, keepdim=True).clamp_min(1e-6)
    side = torch.stack([-e[:, 1], e[:, 0]], dim=1)
    cos, sin = _GLIMPSE_THETA.cos().to(x.dtype), _GLIMPSE_THETA.sin().to(x.dtype)
    direction = cos[None, :, None] * e[:, None, :] + sin[None, :, None] * side[:, None, :]
    grid = centre[:, None, None, :] + (
        direction[:, :, None, :] * _GLIMPSE_R.to(x.dtype)[None, None, :, None]
    )  # (N, angles, radii, 2)
    polar = F.grid_sample(
        masks[:, :1], grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )
    return polar, centre


# Candidate turns of the table (relative to its angle now), every 10 degrees all round, and the
# lane each is judged by: LANE_ALONG x LANE_ACROSS samples of the clutter from the retracted palm
# to past the goal, the palm's half-width and a margin to each side.
TURN_CANDIDATES = torch.deg2rad(torch.arange(-180.0, 180.0, 10.0))
LANE_ALONG, LANE_ACROSS = 24, 7
_LANE_HALF_WIDTH = robot.PALM_WIDTH / 2 + 0.01
_LANE_START = float(limits.INITIAL_STATE[1]) - robot.PALM_DEPTH
_LANE_PAST_GOAL = 0.04  # metres beyond the goal's centre (about where the finger tips end up)
# World metres <-> affine_grid coordinates (an affine map: the camera looks straight down).
_GRID_ORIGIN = torch.tensor(grid_coordinates(np.zeros(2)), dtype=torch.float32)
_GRID_SCALE = torch.tensor(
    grid_coordinates(np.eye(2)) - grid_coordinates(np.zeros(2)), dtype=torch.float32
).T  # columns: the images of the world's unit x and y


def grid_to_world(points: torch.Tensor) -> torch.Tensor:
    """(N, 2) affine_grid coordinates -> world metres (the inverse of grid_coordinates)."""
    origin, scale = _GRID_ORIGIN.to(points.dtype), _GRID_SCALE.to(points.dtype)
    return torch.linalg.solve(scale, (points - origin).T).T


# The goal's offset from the gripper is given in these units (about the reach's range).
_GRIPPER_GOAL_SCALE = 0.2  # metres
# The share of the image a goal of radius 0.03 m covers (0.5%): its seen pixels' share over
# this is about 1 when all of it is seen.
_GOAL_SHARE = math.pi * 0.03**2 / camera.VIEW_SIZE**2


def goal_in_gripper(x: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """(N, 3): the goal's centre relative to the gripper's (palm and fingers), along the arm and
    to its left (robot.arm_frame's axes), in units of 0.2 m, and the share of the goal that is
    seen (about 1 for a whole goal; near 0 where it is hidden, when the offsets mean nothing).

    x: (N, 3, s, s) binarised or pooled frame; state: (N, 5) preprocess.state_features (the
    arm's rotation gives the axes). Both centres are their pixels' centroids, so a shift of the
    whole frame (training's augmentation) leaves the offsets as they are; at a given opening
    the gripper's centroid is a fixed point of the gripper, which the head learns. A gripper
    drawn over part of the goal moves the goal's centroid a little toward its uncovered side.
    """
    r, g, b = x[:, 0], x[:, 1], x[:, 2]
    # As in goal_centre: pooled blends count only where mostly goal, or gripper (colour 011).
    goal, seen = _centroid((r * g * (1 - b) - 0.5).clamp_min(0))
    gripper, _ = _centroid(((1 - r) * g * b - 0.5).clamp_min(0))
    offset = grid_to_world(goal) - grid_to_world(gripper)
    rotation = preprocess.joints_from_features(state.to(x.dtype))[:, 0]
    ahead = torch.stack([-rotation.sin(), rotation.cos()], dim=1)
    left = torch.stack([-rotation.cos(), -rotation.sin()], dim=1)
    _, h, w = r.shape
    return torch.stack(
        [
            (offset * ahead).sum(1) / _GRIPPER_GOAL_SCALE,
            (offset * left).sum(1) / _GRIPPER_GOAL_SCALE,
            (seen * (2.0 / (h * w * _GOAL_SHARE))).clamp_max(2.0),  # bounded in any frame
        ],
        dim=1,
    )


def candidate_lanes(x: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The clutter along the lane to the goal after each candidate turn, and which turns exist.

    x: (N, 3, s, s) binarised or pooled frame; state: (N, 5) preprocess.state_features. The goal
    is where its pixels' centroid is (goal_centre); a turn θ of the table carries it, and the
    clutter, by θ about the table's centre (the world's origin). Returns, per turn, (N, K,
    LANE_ALONG * LANE_ACROSS + 1): the clutter samples (colour_masks' clutter mask, sampled
    bilinearly at the points of the straight lane from the arm's base to the turned goal, in the
    turned scene), last the reach (m, base to the turned goal); and the (N, K) mask of the turns
    within the turntable's limits from its angle now.
    """
    masks = colour_masks(x)
    dtype = x.dtype
    origin, scale = _GRID_ORIGIN.to(dtype), _GRID_SCALE.to(dtype)
    goal = grid_to_world(goal_centre(masks))  # (N, 2) world, m
    turns = TURN_CANDIDATES.to(dtype)
    cos, sin = turns.cos(), turns.sin()
    rotation = torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)
    turned = torch.einsum("kij,nj->nki", rotation, goal)  # (N, K, 2)
    base = torch.tensor(limits.ARM_BASE, dtype=dtype)
    reach = (turned - base).norm(dim=-1).clamp_min(1e-6)  # (N, K)
    ahead = (turned - base) / reach[..., None]
    side = torch.stack([-ahead[..., 1], ahead[..., 0]], dim=-1)
    t = torch.linspace(0.0, 1.0, LANE_ALONG, dtype=dtype)
    s = _LANE_START + t[None, None, :] * (reach[..., None] + _LANE_PAST_GOAL - _LANE_START)
    u = torch.linspace(-_LANE_HALF_WIDTH, _LANE_HALF_WIDTH, LANE_ACROSS, dtype=dtype)
    points = (
        base
        + s[..., :, None, None] * ahead[:, :, None, None, :]
        + u[None, None, None, :, None] * side[:, :, None, None, :]
    )  # (N, K, along, across, 2): in the turned scene
    # What is at p after the turn was at R(-θ) p before it.
    source = torch.einsum("kji,nkabj->nkabi", rotation, points)
    grid = source @ scale.T + origin
    n, k = goal.shape[0], len(turns)
    # Pooled blends of other colours (the wall's edge: grey) read as a little clutter: count
    # mostly-clutter blocks only; then blurred by a pixel each way, so that an object between two
    # samples still shows.
    clutter = (2 * masks[:, :1] - 1).clamp_min(0)
    clutter = F.avg_pool2d(clutter, 3, stride=1, padding=1, count_include_pad=False)
    lanes = F.grid_sample(
        clutter, grid.view(n, k, -1, 2), mode="bilinear", padding_mode="zeros", align_corners=False
    )
    table = torch.atan2(state[:, 3], state[:, 4]).to(dtype)
    possible = (table[:, None] + turns[None, :]).abs() <= math.pi + 1e-6
    return torch.cat([lanes[:, 0], reach[..., None]], dim=-1), possible


def spatial_softmax(maps: torch.Tensor, temperature: torch.Tensor) -> torch.Tensor:
    """(N, K, H, W) feature maps -> (N, 2K) expected (x, y) positions in [-1, 1] of each map.

    temperature: a scalar, or (K, 1) one per map.
    """
    n, k, h, w = maps.shape
    ys = torch.linspace(-1.0, 1.0, h, device=maps.device, dtype=maps.dtype)
    xs = torch.linspace(-1.0, 1.0, w, device=maps.device, dtype=maps.dtype)
    # A product and matrix products rather than a division and broadcast sums: the same
    # function, cheaper with its gradient on the CPU. The trunk's channels-last maps are read
    # as (N, H * W, K) without a copy.
    if maps.is_contiguous(memory_format=torch.channels_last):
        flat = maps.permute(0, 2, 3, 1).reshape(n, h * w, k)
        scale = temperature.reciprocal().reshape(1, 1, -1) if temperature.ndim else 1 / temperature
        weights = F.softmax(flat * scale, dim=1).view(n, h, w, k)
        return torch.cat([xs @ weights.sum(1), ys @ weights.sum(2)], dim=1)
    weights = F.softmax(maps.flatten(2) * temperature.reciprocal(), dim=-1).view(n, k, h, w)
    return torch.cat([weights.sum(2) @ xs, weights.sum(3) @ ys], dim=1)


class KeypointPolicy(Policy):
    """Conv trunk -> spatial-softmax keypoints (+ the arm's state) -> MLP -> tanh.

    With `members` M > 1 it holds M such networks as one (grouped convolutions, a grouped head),
    each initialised independently and trained on the same batches; it acts by the median of
    their controls (forward_members gives each one's, for training).
    """

    def __init__(self, architecture: KeypointArchitecture | None = None) -> None:
        super().__init__()
        self.architecture = architecture or KeypointArchitecture()
        a = self.architecture
        m, c, half = a.members, a.channels, a.channels // 2 or 1
        if a.image_keypoints:
            self.trunk = nn.Sequential(
                # each output channel its own
                nn.Conv2d(6 if a.table_frame else 3, m * half, 5, stride=2, padding=2),
                nn.ReLU(),
                nn.Conv2d(m * half, m * c, 3, stride=2, padding=1, groups=m),
                nn.ReLU(),
                nn.Conv2d(m * c, m * c, 3, padding=1, groups=m),
                nn.ReLU(),
                nn.Conv2d(m * c, m * a.keypoints, 1, groups=m),
            )
            # oneDNN's convolutions, their backward pass above all, take fewer CPU seconds on
            # channels-last tensors (benchmarks/train.py); forward_members makes the input so too.
            self.trunk.to(memory_format=torch.channels_last)
            self.log_temperature = nn.Parameter(torch.zeros(() if m == 1 else (m, 1)))
        inputs = (2 * a.keypoints if a.image_keypoints else 0) + (
            preprocess.STATE_FEATURES if a.use_state else 0
        )
        if a.lane_glimpse:
            g = GLIMPSE_CHANNELS
            # (N, radii, angles): each layer circular over the angle.
            self.glimpse = nn.Sequential(
                nn.Conv1d(GLIMPSE_RADII, m * g, 3, padding=1, padding_mode="circular"),
                nn.ReLU(),
                nn.Conv1d(m * g, m * g, 3, padding=1, padding_mode="circular", groups=m),
                nn.ReLU(),
            )
            inputs += g * GLIMPSE_ANGLES + 2  # and where the goal is
        if a.turn_candidates:
            # per candidate: its lane, its reach, how far it turns, the arm's state
            lane = LANE_ALONG * LANE_ACROSS + 2 + preprocess.STATE_FEATURES
            self.turn_scorer = nn.Sequential(
                nn.Linear(lane, 32), nn.ReLU(), nn.Linear(32, 32), nn.ReLU(), nn.Linear(32, 1)
            )
            inputs += 2  # the chosen turn, and how much the choice turns on average
        if a.gripper_goal:
            inputs += 3
        if m == 1:
            self.head = nn.Sequential(
                nn.Linear(inputs, a.hidden),
                nn.ReLU(),
                nn.Linear(a.hidden, a.hidden),
                nn.ReLU(),
                nn.Linear(a.hidden, N_CONTROLS),
            )
        else:  # M heads at once: 1x1 grouped convolutions over (N, M * features, 1)
            self.head = nn.Sequential(
                nn.Conv1d(m * inputs, m * a.hidden, 1, groups=m),
                nn.ReLU(),
                nn.Conv1d(m * a.hidden, m * a.hidden, 1, groups=m),
                nn.ReLU(),
                nn.Conv1d(m * a.hidden, m * N_CONTROLS, 1, groups=m),
            )
        if a.small_head:
            # A new policy holds still (tanh(0) = 0): the gripper, which people leave at the
            # policy's own control, stays as it starts instead of drifting with random weights.
            with torch.no_grad():
                self.head[-1].weight.mul_(0.01)
                self.head[-1].bias.zero_()

    @property
    def uses_state(self) -> bool:
        return self.architecture.use_state

    def forward(self, x: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """(N, 3, 250, 250) 0/1 input and (N, 5) state features (when it reads them) -> (N, 4)."""
        k = self.architecture.pool
        return self.forward_pooled(F.avg_pool2d(x, k) if k > 1 else x, state)

    def forward_pooled(self, x: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """forward() on the already average-pooled input (N, 3, 250 // pool, 250 // pool)."""
        out = self.forward_members(x, state)
        return out[:, 0] if out.shape[1] == 1 else out.median(dim=1).values

    def forward_members(
        self,
        x: torch.Tensor,
        state: torch.Tensor | None = None,
        gripper_goal: torch.Tensor | None = None,
        lanes: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Each member's normalised control (N, M, 4) for the average-pooled input.

        gripper_goal, lanes: goal_in_gripper's and candidate_lanes' measures of these frames
        where they are known already (training measures each frame once, unshifted, as acting
        sees it: training.frame_measures); None: measured here from x.
        """
        a = self.architecture
        m, n = a.members, x.shape[0]
        if self.uses_state and state is None:
            raise ValueError("this keypoint network reads the robot's state: pass state")
        points = x.new_zeros(n, m, 0)
        if a.image_keypoints:
            temperature = self.log_temperature.exp()
            if m > 1:
                temperature = temperature.repeat_interleave(a.keypoints, dim=0)  # (M * K, 1)
            image = x
            if a.table_frame:
                image = torch.cat([x, table_frame_view(x, state)], dim=1)
            image = image.contiguous(memory_format=torch.channels_last)
            points = spatial_softmax(self._keypoint_maps(image), temperature)  # (N, 2MK): xs, ys
            points = points.view(n, 2, m, a.keypoints).transpose(1, 2).reshape(n, m, -1)
        if a.lane_glimpse:
            polar, goal = lane_glimpse(x)
            seen = self.glimpse(polar.transpose(2, 3).flatten(1, 2)).view(n, m, -1)
            points = torch.cat([points, seen, goal[:, None, :].expand(n, m, 2)], dim=2)
        turn = None
        if a.turn_candidates:
            turn, spread = self.chosen_turn(x, state, lanes)
            points = torch.cat([points, turn[:, None, None], spread[:, None, None]], dim=2)
        if a.gripper_goal:
            if gripper_goal is None:
                gripper_goal = goal_in_gripper(x, state)
            points = torch.cat([points, gripper_goal[:, None, :].expand(n, m, 3)], 2)
        if self.uses_state:
            state = state.to(points.dtype)[:, None, :].expand(n, m, state.shape[-1])
            points = torch.cat([points, state], dim=2)
        if m == 1:
            out = torch.tanh(self.head(points))
            return out if turn is None else torch.cat([out[..., :3], turn[:, None, None]], dim=2)
        return torch.tanh(self.head(points.reshape(n, -1, 1)).view(n, m, N_CONTROLS))

    def _keypoint_maps(self, image: torch.Tensor) -> torch.Tensor:
        """The trunk's (N, M * K, H, W) maps, channels-last. One network's last 1x1 convolution
        runs as a matrix product over the pixels: the same function, about half the CPU time of
        oneDNN's 1x1 convolution with its gradient at these sizes."""
        if self.architecture.members > 1:
            return self.trunk(image)
        last = self.trunk[-1]
        features = self.trunk[:-1](image).permute(0, 2, 3, 1)  # (N, H, W, C), no copy
        weight = last.weight.view(last.out_channels, last.in_channels)
        return F.linear(features, weight, last.bias).permute(0, 3, 1, 2)

    def chosen_turn(
        self,
        x: torch.Tensor,
        state: torch.Tensor,
        lanes: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(N,) normalised turntable control: the candidate turns' controls (each clipped to a
        step) weighted by the softmax of their lanes' scores; and (N,) that weighting's mean
        |control| (near 1 while a far turn is chosen). lanes: candidate_lanes(x, state)."""
        lanes, possible = candidate_lanes(x, state) if lanes is None else lanes
        turns = TURN_CANDIDATES.to(x.dtype)
        n, k = possible.shape
        features = torch.cat(
            [
                lanes,
                (turns.abs() / math.pi).expand(n, k)[..., None],
                state.to(x.dtype)[:, None, :].expand(n, k, state.shape[-1]),
            ],
            dim=-1,
        )
        score = self.turn_scorer(features).squeeze(-1).masked_fill(~possible, float("-inf"))
        # kept for training's cross-entropy of the choice (TrainingConfig.turn_choice_weight)
        self.turn_log_weights = F.log_softmax(score, dim=-1)
        weights = self.turn_log_weights.exp()
        control = (turns / float(STEP_BOUNDS[3])).clamp(-1.0, 1.0)
        return weights @ control, weights @ control.abs()

    def pooled_input(self, counts: np.ndarray | torch.Tensor) -> torch.Tensor:
        """preprocess.pool_binary counts (N, 3, s, s) uint8 -> forward_pooled's float input
        (in the counts' memory layout)."""
        k = self.architecture.pool
        return torch.as_tensor(counts).to(self.device, torch.float32).mul_(1.0 / (k * k))

    def act_normalised(self, frames: np.ndarray, states: np.ndarray | None) -> torch.Tensor:
        counts = preprocess.pool_binary(preprocess.binarise(frames), self.architecture.pool)
        return self.forward_pooled(
            self.pooled_input(counts), self._state_input(states, len(frames))
        )


class PolicyController:
    """A policy where a supervisor's `control(Observation)` is expected (evaluation, roll-outs)."""

    def __init__(self, policy: Policy, *, tier: str = "policy") -> None:
        self.policy = policy
        self.tier = tier
        self.cost_per_demo = 0.0

    def control(self, obs: Observation) -> np.ndarray:
        """The policy's physical control for the observation's frame and the robot's state."""
        return self.policy.act(obs.frame, obs.state)
