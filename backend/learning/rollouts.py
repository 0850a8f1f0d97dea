"""Roll-outs: one T-step episode of a controller from a scene configuration, with what it saw.

A roll-out records, for every step t = 0..T-1, the frame and robot state the controller was shown,
the controller's own control and the control actually executed (they differ only under β-mixing),
and optionally a snapshot of the physics world, so that a programmatic tier can label the stored
frames later, long after the roll-out ran (`label_rollout`). That is how the worker labels: it rolls
out the policy in one job and labels or hands out the frames in others.

Roll-outs run in the gym env `Ladder/GraspInClutter-v0` through the episode loop that `ladder sim
evaluate` runs a supervisor with (backend.supervisors.evaluate.drive): reset with the configuration
and the seed, the controller shown Observation(state, frame, world) at each step, its control sent
as the env's float32 action. So a supervisor scores the same here as there, episode for episode.

A label for a policy's frame is what the tier corrects and the policy's own control elsewhere
(backend.supervisors.base.as_label): the simulated people correct rotation, extension and the
turntable, as the labelling page lets a person, and their label's gripper is the policy's own.
Both ways of labelling (riding along, `label_rollout`) apply it here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import gymnasium
import numpy as np

from backend.sim.config import SceneConfig
from backend.sim.limits import (
    IMAGE_SIZE,
    STEP_BOUNDS,
    T,
    clip_control,
    denormalise_action,
    normalise_control,
)
from backend.sim.world import World
from backend.supervisors.base import Observation, as_label
from backend.supervisors.evaluate import drive, env_action, make_env, reset_for_episode

# Perturbed by `action_noise`: rotation, extension and the turntable; a dropped grasp is not a
# small error a learner makes.
NOISY_JOINTS = np.array([1.0, 1.0, 0.0, 1.0])


@runtime_checkable
class Controller(Protocol):
    """Anything that drives the robot: a supervisor, or a trained policy (PolicyController)."""

    def control(self, obs: Observation) -> np.ndarray:
        """A physical control [Δθ, Δr, Δg, Δφ] within limits.STEP_BOUNDS."""
        ...


@dataclass
class Rollout:
    """One episode. Arrays are indexed by step t = 0..T-1 (what was seen before control t).

    frames: (T, 250, 250, 3) uint8. states: (T, 4) float64.
    policy_controls: the rolled-out controller's own control at each step (physical units).
    executed_controls: what the robot executed (the supervisor's control on β-mixed steps and
      from a takeover on).
    supervisor_controls: the supervisor's control at every step when one rode along, else None.
    snapshots: World.snapshot() at each step when kept (keep_worlds=True), else None.
    outcome: 0/1/2 at the end of the episode.
    """

    config: SceneConfig
    seed: int
    frames: np.ndarray
    states: np.ndarray
    policy_controls: np.ndarray
    executed_controls: np.ndarray
    outcome: int
    supervisor_controls: np.ndarray | None = None
    snapshots: list[Any] | None = None
    beta: float = 0.0
    mixed_steps: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    takeover_step: int | None = None  # the step from which the supervisor drove, if it took over

    def __len__(self) -> int:
        return int(self.frames.shape[0])


def checked_control(control: np.ndarray, who: str) -> np.ndarray:
    """A controller's output as a float64 4-vector within the step bounds, or a ValueError."""
    array = np.asarray(control, dtype=np.float64)
    if array.shape != (4,):
        raise ValueError(f"{who} returned a control of shape {array.shape}, expected (4,)")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{who} returned a control with NaN or infinite components: {array}")
    # Controllers are meant to stay within the bounds; clip float noise at the edge, like the env.
    return clip_control(array)


def rollout(
    controller: Controller,
    config: SceneConfig,
    *,
    seed: int,
    beta: float = 0.0,
    supervisor: Controller | None = None,
    keep_worlds: bool = False,
    steps: int = T,
    env: gymnasium.Env | None = None,
    action_noise: float = 0.0,
    takeover: float | None = None,
) -> Rollout:
    """Run `controller` for `steps` steps from `config` in the gym env (a new one unless given).

    With a supervisor, it is asked at every step (its controls are recorded as labels) and, with
    probability `beta` per step (seeded by `seed`), its control is executed instead of the
    controller's. Both are shown the frame, the state and the live world (a policy reads only
    the frame; the simulated tiers read the world and copy it before planning on it).
    The env is reset with `seed`, and so are controllers and supervisors with a `reset(seed=)`
    (the simulated tiers), so an episode is a function of its configuration and seed.

    `action_noise` > 0 perturbs what is executed (not what is recorded as the controllers'
    controls) by Gaussian noise of that standard deviation in the env's [-1, 1] action units, on
    every joint but the gripper: demonstrations so perturbed (DART, Laskey et al. 2017) show the
    supervisor recovering from the small errors a learner will make, at the same labels' cost.

    `takeover` (with a supervisor): at the first step where the supervisor's label differs from
    the controller's control by more than this on some joint (in the env's [-1, 1] action units),
    the supervisor takes the controls and drives to the episode's end, as an expert intervenes in
    HG-DAgger (Kelly et al. 2019). The labels then hold the states where the learner went wrong
    and the supervisor's recovery from them, not a long tail of corrections from states that the
    learner's own mistakes led to; `takeover_step` and `mixed_steps` record where it began.
    """
    if not 0.0 <= action_noise <= 2.0:
        raise ValueError(f"action_noise must be in [0, 2], got {action_noise}")
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta must be in [0, 1], got {beta}")
    if beta > 0.0 and supervisor is None:
        raise ValueError("beta > 0 mixes in a supervisor's controls: pass supervisor=")
    if not 1 <= steps <= T:
        raise ValueError(f"steps must be in [1, {T}], got {steps}")
    if takeover is not None and (supervisor is None or not 0.0 <= takeover <= 2.0):
        raise ValueError(f"takeover needs supervisor= and a threshold in [0, 2], got {takeover}")
    rng = np.random.default_rng(seed)
    mixed = rng.random(steps) < beta if beta > 0.0 else np.zeros(steps, dtype=bool)
    noise = rng.normal(0.0, action_noise, (steps, 4)) * NOISY_JOINTS if action_noise else None
    frames = np.empty((steps, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
    states = np.empty((steps, 4), dtype=np.float64)
    own = np.empty((steps, 4), dtype=np.float64)
    executed = np.empty((steps, 4), dtype=np.float64)
    labels = np.empty((steps, 4), dtype=np.float64) if supervisor is not None else None
    snapshots: list[Any] | None = [] if keep_worlds else None
    takeover_step = None

    def act(t: int, obs: Observation) -> np.ndarray:
        nonlocal takeover_step
        frame, state, world = obs.frame, obs.state, obs.world
        frames[t] = frame
        states[t] = state
        if snapshots is not None:
            snapshots.append(world.snapshot())
        own[t] = checked_control(
            controller.control(Observation(state.copy(), frame, world=world)), "controller"
        )
        if supervisor is controller:  # asking twice would advance a noisy supervisor twice
            labels[t] = own[t]
        elif supervisor is not None:
            control = supervisor.control(Observation(state.copy(), frame, world=world))
            labels[t] = as_label(supervisor, checked_control(control, "supervisor"), own[t])
        if takeover is not None and takeover_step is None:
            gap = np.abs(normalise_control(labels[t]) - normalise_control(own[t]))
            if gap.max() > takeover:
                takeover_step = t
                mixed[t:] = True
        # Record what the world was given: the env's float32 action, in physical units.
        action = env_action(labels[t] if mixed[t] else own[t], None if noise is None else noise[t])
        executed[t] = denormalise_action(action.astype(np.float64))
        return action

    riding = supervisor is not None and supervisor is not controller
    resets = [controller, supervisor] if riding else [controller]
    own_env = env is None
    env = make_env() if own_env else env
    try:
        outcome = drive(env, config, act, seed=int(seed), resets=resets, steps=steps)
    finally:
        if own_env:
            env.close()

    return Rollout(
        config=config,
        seed=seed,
        frames=frames,
        states=states,
        policy_controls=own,
        executed_controls=executed,
        outcome=outcome,
        supervisor_controls=labels,
        snapshots=snapshots,
        beta=beta,
        mixed_steps=mixed,
        takeover_step=takeover_step,
    )


def label_rollout(supervisor: Controller, stored: Rollout) -> np.ndarray:
    """A programmatic tier's labels for every frame of a stored roll-out, (T, 4) physical.

    The supervisor is shown each frame with its state and the world restored from its snapshot,
    exactly what it would have seen riding along during the roll-out; components it does not
    correct are the roll-out's policy controls (as_label), as when riding along.
    """
    if stored.snapshots is None or len(stored.snapshots) != len(stored):
        raise ValueError("label_rollout needs the roll-out's world snapshots (keep_worlds=True)")
    labels = np.empty((len(stored), 4), dtype=np.float64)
    reset_for_episode(supervisor, stored.seed)
    for t, snapshot in enumerate(stored.snapshots):
        obs = Observation(
            stored.states[t].copy(), stored.frames[t], world=World.from_snapshot(snapshot)
        )
        control = checked_control(supervisor.control(obs), "supervisor")
        labels[t] = as_label(supervisor, control, stored.policy_controls[t])
    return labels


def check_labels(labels: np.ndarray | Sequence, frames: int, who: str = "labels") -> np.ndarray:
    """`frames` labels as a (frames, 4) float64 array within the step bounds, or ValueError."""
    array = np.asarray(labels, dtype=np.float64)
    if array.shape != (frames, 4):
        raise ValueError(f"{who} must have shape ({frames}, 4), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{who} contain NaN or infinite values")
    over = np.abs(array) > STEP_BOUNDS * (1.0 + 1e-9)
    if np.any(over):
        t, c = map(int, np.argwhere(over)[0])
        raise ValueError(
            f"{who}[{t}] component {c} = {array[t, c]:.6g} exceeds the step bound "
            f"{STEP_BOUNDS[c]:.6g}"
        )
    return np.clip(array, -STEP_BOUNDS, STEP_BOUNDS)
