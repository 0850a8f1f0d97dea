"""The episode loop (`drive`), and a supervisor run through it: one episode, or a set of them ->
outcomes 0/1/2. Roll-outs (backend.learning.rollouts) and the hierarchy experiment drive the env
through the same loop, so a controller scores the same everywhere, episode for episode.

Episodes go through `gymnasium.make("backend.sim:Ladder/GraspInClutter-v0")`, the same env any
outside library sees, and the supervisor is shown Observation(state, frame, world) at each step
(the world for the tiers allowed to look at it). An episode is described either by a
SceneConfig (the test set: `reset(options={"config": c})`) or by an int seed for the env's own
scene sampler (`reset(seed=s)`, with the env's clutter and shape settings).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence

import gymnasium
import numpy as np

import backend.sim  # noqa: F401  (registers the env id)
from backend.sim import limits
from backend.sim.config import SceneConfig
from backend.supervisors.base import Observation, Supervisor

ENV_ID = "backend.sim:Ladder/GraspInClutter-v0"
Episode = SceneConfig | int


def make_env(*, clutter: tuple[int, int] = (0, 8), shapes: str = "train") -> gymnasium.Env:
    return gymnasium.make(ENV_ID, render_mode="rgb_array", clutter=clutter, shapes=shapes)


def reset_for_episode(controller: object, seed: int) -> None:
    """Start a controller's episode from `seed` if it keeps per-episode state (noise, plans)."""
    reset = getattr(controller, "reset", None)
    if callable(reset):
        reset(seed=int(seed))


def env_action(control: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
    """The env's float32 action for a physical control: clipped to the step bounds, scaled to
    [-1, 1], plus `noise` (in action units) if given, clipped again."""
    action = limits.normalise_control(limits.clip_control(control))
    return np.clip(action if noise is None else action + noise, -1.0, 1.0).astype(np.float32)


def drive(
    env: gymnasium.Env,
    episode: Episode,
    act: Callable[[int, Observation], np.ndarray],
    *,
    seed: int | None = None,
    resets: Sequence[object] = (),
    steps: int | None = None,
    on_frame: Callable[[np.ndarray], None] | None = None,
) -> int:
    """The episode loop: reset `env` to `episode`, step it with act(t, observation) -> the env's
    action until the episode ends (or after `steps` steps); returns the final outcome (0/1/2).

    A SceneConfig episode resets with `seed` (0 if None); an int episode is the env sampler's
    seed and the episode's seed. Each of `resets` is reset with the episode's seed when it has a
    reset(seed=). The observation holds the world's exact float64 state (a fresh copy; the env's
    is float32), the frame and the live world. on_frame, if given, receives every frame shown,
    then the final one.
    """
    if isinstance(episode, SceneConfig):
        seed = 0 if seed is None else int(seed)
        obs, info = env.reset(seed=seed, options={"config": episode})
    elif isinstance(episode, int | np.integer) and not isinstance(episode, bool):
        seed = int(episode)
        obs, info = env.reset(seed=seed)
    else:
        raise ValueError(f"an episode is a SceneConfig or an int seed, got {episode!r}")
    for controller in resets:
        reset_for_episode(controller, seed)
    world = env.unwrapped.world
    outcome = int(info["outcome"])
    t = 0
    while steps is None or t < steps:
        frame = obs["image"]
        if on_frame is not None:
            on_frame(frame)
        action = act(t, Observation(state=world.state, frame=frame, world=world))
        obs, _, terminated, truncated, info = env.step(action)
        outcome = int(info["outcome"])
        t += 1
        if terminated or truncated:
            break
    if on_frame is not None:
        on_frame(obs["image"])
    return outcome


def run_episode(
    env: gymnasium.Env,
    supervisor: Supervisor,
    episode: Episode,
    *,
    seed: int | None = None,
    on_frame: Callable[[np.ndarray], None] | None = None,
) -> int:
    """Let `supervisor` drive one episode to its end; returns the final outcome (0/1/2).

    seed seeds a config episode's env (camera noise) and the supervisor's reset(seed=), for tiers
    with per-episode randomness; a seed episode uses its own seed for both.
    on_frame, if given, receives every frame the supervisor was shown, then the final one.
    """

    def act(t: int, obs: Observation) -> np.ndarray:
        return env_action(supervisor.control(obs))

    return drive(env, episode, act, seed=seed, resets=(supervisor,), on_frame=on_frame)


def evaluate_supervisor(
    supervisor: Supervisor,
    episodes: Sequence[Episode],
    *,
    clutter: tuple[int, int] = (0, 8),
    shapes: str = "train",
    progress: bool = False,
) -> list[int]:
    """Outcomes of `supervisor` on each episode, in order (configs, or seeds for the sampler).

    clutter and shapes configure the env's sampler and so matter only for seed episodes.
    progress shows a tqdm bar on stderr.
    """
    if len(episodes) == 0:
        raise ValueError("evaluate_supervisor needs at least one episode")
    from tqdm import tqdm

    env = make_env(clutter=clutter, shapes=shapes)
    try:
        bar = tqdm(episodes, desc="evaluate", unit="episode", file=sys.stderr, disable=not progress)
        return [run_episode(env, supervisor, e, seed=i) for i, e in enumerate(bar)]
    finally:
        env.close()


def score(outcomes: Sequence[int]) -> float:
    """The mean outcome (0-2)."""
    if len(outcomes) == 0:
        raise ValueError("no outcomes to score")
    return float(sum(outcomes)) / len(outcomes)
