"""Evaluation: any controller (a trained policy or a supervisor) on the test set -> outcomes, score.

Episodes run in worker processes (spawned, so this is safe under any start method and with
torch), one configuration at a time, and the outcomes come back in configuration order. Each
episode is a pure function of (controller, configuration, seed): every process builds its own
controller, episodes reset it with their seed when it can be reset, and torch runs on one thread
in serial and parallel runs alike, so a parallel evaluation equals a serial one exactly.

Pass either a controller (it is pickled to the processes) or a picklable factory that builds one,
such as `PolicyFile(path)` or `functools.partial(make_supervisor, "sim_crowd")`; a factory is
cheaper for the paper's 37-million-parameter policy than shipping its weights.
"""

from __future__ import annotations

import multiprocessing
import pickle
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from backend.learning.rollouts import Controller, rollout
from backend.sim.config import SceneConfig
from backend.sim.limits import T
from backend.sim.outcome import Outcome
from backend.sim.scenes import TEST_SET
from backend.supervisors.evaluate import make_env

MAX_OUTCOME = 2

ControllerSource = Controller | Callable[[], Controller]


@dataclass(frozen=True)
class EvaluationResult:
    """Per-configuration outcomes (0/1/2, in the configurations' order) and their mean."""

    outcomes: list[int]
    score: float

    @property
    def fraction(self) -> float:
        """The score as a fraction of the best possible (2)."""
        return self.score / MAX_OUTCOME

    def confidence_interval(self, confidence: float = 0.95) -> tuple[float, float]:
        return score_confidence_interval(self.outcomes, confidence)

    def to_dict(self) -> dict[str, Any]:
        return {"outcomes": list(self.outcomes), "score": self.score}


class PolicyFile:
    """A picklable factory: the trained policy saved at `path`, as a controller."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise ValueError(f"no policy file at {self.path}")

    def __call__(self) -> Controller:
        from backend.learning.policy import Policy, PolicyController

        return PolicyController(Policy.load(self.path))

    def __repr__(self) -> str:
        return f"PolicyFile({str(self.path)!r})"


def evaluate(
    controller: ControllerSource,
    configs: Sequence[SceneConfig] = TEST_SET,
    *,
    processes: int = 2,
    seed: int = 0,
    steps: int = T,
    progress: bool = False,
) -> EvaluationResult:
    """Roll `controller` out once from each configuration; outcomes in order and their mean.

    Episode i runs with seed `seed + i` (with seed=0, as `ladder sim evaluate` runs the test
    set, so a supervisor gets the same outcomes from both). processes=1 runs in this process.
    """
    configs = list(configs)
    if not configs:
        raise ValueError("evaluate needs at least one configuration")
    if not isinstance(processes, int) or isinstance(processes, bool) or processes < 1:
        raise ValueError(f"processes must be a positive integer, got {processes!r}")
    if not _is_factory(controller) and not isinstance(controller, Controller):
        raise ValueError(
            f"{controller!r} is neither a controller (with control(obs)) nor a factory of one"
        )
    jobs = [(i, config, seed + i, steps) for i, config in enumerate(configs)]
    processes = min(processes, len(jobs))
    bar = _bar(len(jobs), progress)
    outcomes: list[int] = []
    if processes == 1:
        with _one_torch_thread():
            built, env = _build(controller), make_env()
            try:
                for job in jobs:
                    outcomes.append(_episode_with(built, env, job))
                    bar.update(1)
            finally:
                env.close()
    else:
        try:
            payload = pickle.dumps(controller)
        except Exception as exc:  # lambdas, open handles, ...: say what to do instead
            raise ValueError(
                f"{controller!r} cannot be sent to worker processes ({exc}); pass a picklable "
                "factory (e.g. PolicyFile(path) or functools.partial(make_supervisor, name)) "
                "or processes=1"
            ) from exc
        context = multiprocessing.get_context("spawn")
        with context.Pool(processes, initializer=_init_process, initargs=(payload,)) as pool:
            for outcome in pool.imap(_episode, jobs, chunksize=1):
                outcomes.append(outcome)
                bar.update(1)
    bar.close()
    return EvaluationResult(outcomes=outcomes, score=sum(outcomes) / len(outcomes))


def score_confidence_interval(
    outcomes: Sequence[int], confidence: float = 0.95, *, resamples: int = 10_000, seed: int = 0
) -> tuple[float, float]:
    """A percentile-bootstrap confidence interval of the score (the mean outcome, 0-2), by
    `scipy.stats.bootstrap`.

    Resampling the per-configuration outcomes needs no normality (20 outcomes of 0/1/2 have
    none) and stays within [0, 2]; the fixed seed makes the interval reproducible.
    """
    values = np.asarray(outcomes, dtype=np.float64)
    if values.ndim != 1 or values.size == 0:
        raise ValueError("score_confidence_interval needs a non-empty list of outcomes")
    if not np.all(np.isin(values, tuple(Outcome))):
        raise ValueError("outcomes must be 0, 1 or 2")
    return mean_confidence_interval(values, confidence, resamples=resamples, seed=seed)


def mean_confidence_interval(
    values: Sequence[float], confidence: float = 0.95, *, resamples: int = 10_000, seed: int = 0
) -> tuple[float, float]:
    """A percentile-bootstrap confidence interval of the mean of any values (per-configuration
    means, differences), by `scipy.stats.bootstrap` with a fixed seed."""
    from scipy.stats import bootstrap  # scipy.stats takes a while to import: only when asked

    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 1 or values.size == 0 or not np.all(np.isfinite(values)):
        raise ValueError("a confidence interval needs a non-empty list of finite values")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if not isinstance(resamples, int) or resamples < 1:
        raise ValueError(f"resamples must be a positive integer, got {resamples!r}")
    if values.size == 1:  # every resample is that one value (scipy asks for two or more)
        return float(values[0]), float(values[0])
    interval = bootstrap(
        (values,),
        np.mean,
        n_resamples=resamples,
        confidence_level=confidence,
        method="percentile",
        rng=np.random.default_rng(seed),
    ).confidence_interval
    return float(interval.low), float(interval.high)


# --- one episode, in whichever process ------------------------------------------------------------


def _is_factory(source: Any) -> bool:
    return isinstance(source, type) or (callable(source) and not hasattr(source, "control"))


def _build(source: ControllerSource) -> Controller:
    built = source() if _is_factory(source) else source
    if not isinstance(built, Controller):
        raise ValueError(f"the factory {source!r} built {built!r}, which has no control(obs)")
    return built


def _episode_with(controller: Controller, env, job: tuple[int, SceneConfig, int, int]) -> int:
    _, config, episode_seed, steps = job
    # rollout() resets the env, and controllers that can be reset, with the episode's seed.
    return rollout(controller, config, seed=episode_seed, steps=steps, env=env).outcome


_PROCESS: dict[str, Any] = {}  # this worker process's controller and env


def _init_process(payload: bytes) -> None:
    torch.set_num_threads(1)  # one process per core; and the same arithmetic as a serial run
    _PROCESS["controller"] = _build(pickle.loads(payload))
    _PROCESS["env"] = make_env()


def _episode(job: tuple[int, SceneConfig, int, int]) -> int:
    return _episode_with(_PROCESS["controller"], _PROCESS["env"], job)


@contextmanager
def _one_torch_thread() -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _bar(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc="evaluate", unit="episode", file=sys.stderr, disable=not enabled)
