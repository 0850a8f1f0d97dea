"""`ladder sim ...`: render a scene, watch a supervisor's roll-out, evaluate a supervisor.

ladder sim render   --seed N --out frame.png [--clutter LO-HI] [--shapes train|test] [--test I]
ladder sim rollout  --supervisor analytical --seed N --out rollout.gif [...]
ladder sim evaluate --supervisor analytical --set test|validation|random [--clutter LO-HI]
                    [--episodes N] [--seed S] [--json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from backend.sim.config import SceneConfig
from backend.sim.scenes import TEST_SET, VALIDATION_SET, get_test_config
from backend.supervisors.base import Supervisor
from backend.supervisors.evaluate import Episode, evaluate_supervisor, make_env, run_episode, score
from backend.supervisors.registry import SUPERVISORS, make_supervisor

SETS = ("test", "validation", "random")
FIXED_SETS = {"test": TEST_SET, "validation": VALIDATION_SET}
ENV_SHAPE_SETS = ("train", "test")
DEFAULT_CLUTTER = "0-8"
DEFAULT_RANDOM_EPISODES = 50


def parse_clutter(text: str) -> tuple[int, int]:
    """'LO-HI' (or a single 'N', meaning exactly N) -> (lo, hi), checked."""
    parts = str(text).strip().split("-")
    try:
        values = [int(p) for p in parts]
    except ValueError:
        values = []
    if len(values) not in (1, 2) or any(v < 0 for v in values):
        raise ValueError(f"--clutter must be LO-HI or N with non-negative integers, got {text!r}")
    lo, hi = values[0], values[-1]
    if hi < lo:
        raise ValueError(f"--clutter {text!r} has HI < LO")
    return lo, hi


def resolve_controller(name_or_path: str) -> Supervisor:
    """What drives the robot for --supervisor: a tier's name (the one place to extend), or a
    trained policy: a policy.pt file, or the folder `ladder train --out` wrote it to."""
    if name_or_path in SUPERVISORS:
        return make_supervisor(name_or_path)
    path = Path(name_or_path)
    if path.suffix == ".pt" or path.is_dir() or "/" in name_or_path:
        from backend.learning.evaluation import PolicyFile

        return PolicyFile(path / "policy.pt" if path.is_dir() else path)()
    raise ValueError(
        f"unknown supervisor {name_or_path!r}; known: {', '.join(sorted(SUPERVISORS))}, "
        "or a trained policy's policy.pt"
    )


def _check_shapes(shapes: str) -> str:
    if shapes not in ENV_SHAPE_SETS:
        raise ValueError(f"--shapes must be one of {', '.join(ENV_SHAPE_SETS)}, got {shapes!r}")
    return shapes


def _episode(args: argparse.Namespace) -> Episode:
    """A test-set configuration when --test is given, else the env's sampled scene for --seed."""
    if args.test is not None:
        return get_test_config(args.test)
    return int(args.seed)


def _save_png(frame: np.ndarray, out: Path) -> None:
    from PIL import Image

    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(frame).save(out)


def _save_gif(frames: list[np.ndarray], out: Path, *, scale: int, fps: float) -> None:
    from PIL import Image

    images = [
        Image.fromarray(np.repeat(np.repeat(f, scale, axis=0), scale, axis=1)) for f in frames
    ]
    out.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(
        out,
        save_all=True,
        append_images=images[1:],
        duration=int(round(1000.0 / fps)),
        loop=0,
        optimize=True,
    )


# --- commands --------------------------------------------------------------------------------


def cmd_render(args: argparse.Namespace) -> int:
    clutter, shapes = parse_clutter(args.clutter), _check_shapes(args.shapes)
    episode = _episode(args)
    env = make_env(clutter=clutter, shapes=shapes)
    try:
        if isinstance(episode, SceneConfig):
            obs, _ = env.reset(seed=int(args.seed), options={"config": episode})
        else:
            obs, _ = env.reset(seed=episode)
        config = env.unwrapped.world.config
    finally:
        env.close()
    out = Path(args.out)
    _save_png(obs["image"], out)
    print(f"wrote {out} ({len(config.clutter)} clutter objects)")
    return 0


def cmd_rollout(args: argparse.Namespace) -> int:
    clutter, shapes = parse_clutter(args.clutter), _check_shapes(args.shapes)
    if args.scale < 1:
        raise ValueError(f"--scale must be a positive integer, got {args.scale}")
    if not args.fps > 0:
        raise ValueError(f"--fps must be positive, got {args.fps}")
    controller = resolve_controller(args.supervisor)
    episode = _episode(args)
    frames: list[np.ndarray] = []
    env = make_env(clutter=clutter, shapes=shapes)
    try:
        outcome = run_episode(env, controller, episode, seed=int(args.seed), on_frame=frames.append)
    finally:
        env.close()
    out = Path(args.out)
    _save_gif(frames, out, scale=args.scale, fps=args.fps)
    print(f"wrote {out} ({len(frames)} frames); outcome {outcome} of 2")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    if args.set not in SETS:
        raise ValueError(f"--set must be one of {', '.join(SETS)}, got {args.set!r}")
    controller = resolve_controller(args.supervisor)
    if args.episodes is not None and args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
    if args.set in FIXED_SETS:
        fixed = FIXED_SETS[args.set]
        if args.clutter is not None or args.shapes is not None:
            raise ValueError(
                f"--clutter and --shapes apply to --set random; the {args.set} set is fixed"
            )
        n = len(fixed) if args.episodes is None else args.episodes
        if n > len(fixed):
            raise ValueError(f"--episodes for the {args.set} set must be at most {len(fixed)}")
        episodes: list[Episode] = list(fixed[:n])
        clutter, shapes = (0, 8), "train"
    else:
        clutter = parse_clutter(args.clutter or DEFAULT_CLUTTER)
        shapes = _check_shapes(args.shapes or "train")
        n = DEFAULT_RANDOM_EPISODES if args.episodes is None else args.episodes
        episodes = [args.seed + i for i in range(n)]
    outcomes = evaluate_supervisor(
        controller, episodes, clutter=clutter, shapes=shapes, progress=not args.no_progress
    )
    mean = score(outcomes)
    if args.json:
        print(json.dumps({"outcomes": outcomes, "score": mean}))
    else:
        print(
            f"{args.supervisor} on {args.set} ({len(outcomes)} episodes): score {mean:.3f} of 2 "
            f"({mean / 2:.0%}); outcomes {outcomes}"
        )
    return 0


# --- parser ------------------------------------------------------------------------------------


def _scene_options(p: argparse.ArgumentParser, *, defaults: bool = True) -> None:
    p.add_argument(
        "--clutter",
        default=DEFAULT_CLUTTER if defaults else None,
        metavar="LO-HI",
        help="clutter objects per sampled scene, e.g. 0-8 or 4 (default 0-8)",
    )
    p.add_argument(
        "--shapes",
        default="train" if defaults else None,
        metavar="train|test",
        help="the shape set sampled scenes draw from (default train)",
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    sim = subparsers.add_parser("sim", help="the simulator: render, roll out, evaluate")
    commands = sim.add_subparsers(dest="sim_command", required=True, metavar="SUBCOMMAND")

    render = commands.add_parser("render", help="render a scene's first frame to a PNG")
    render.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    render.add_argument("--out", required=True, help="PNG file to write")
    render.add_argument("--test", type=int, metavar="I", help="render test configuration I")
    _scene_options(render)
    render.set_defaults(func=cmd_render)

    rollout = commands.add_parser("rollout", help="a supervisor's roll-out as an animated GIF")
    rollout.add_argument("--supervisor", required=True, help="tier name, e.g. analytical")
    rollout.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    rollout.add_argument("--out", required=True, help="GIF file to write")
    rollout.add_argument("--test", type=int, metavar="I", help="roll out test configuration I")
    rollout.add_argument("--scale", type=int, default=2, help="pixel upscaling (default 2)")
    rollout.add_argument("--fps", type=float, default=10.0, help="frames per second (default 10)")
    _scene_options(rollout)
    rollout.set_defaults(func=cmd_rollout)

    evaluate = commands.add_parser("evaluate", help="outcomes and score of a supervisor")
    evaluate.add_argument("--supervisor", required=True, help="tier name, e.g. analytical")
    evaluate.add_argument(
        "--set", required=True, metavar="test|validation|random", help="episodes to run"
    )
    evaluate.add_argument("--episodes", type=int, help="how many (default: 20 test, 50 random)")
    evaluate.add_argument(
        "--seed", type=int, default=0, help="first seed of --set random (default 0)"
    )
    evaluate.add_argument("--json", action="store_true", help='print {"outcomes", "score"}')
    evaluate.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    _scene_options(evaluate, defaults=False)
    evaluate.set_defaults(func=cmd_evaluate)
