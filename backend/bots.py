"""Simulated people: REST clients that sign in and label assignments like crowd workers or experts.

A bot does what a person in the browser does, through the public API only: sign in (OAuth2
password flow), ask for an assignment of its tier, look at every frame, submit one label per frame,
repeat. Its labels are the simulated supervisors' controls (backend.supervisors.sim_crowd for a
crowd bot, sim_expert for an expert bot), computed on the physics world at each frame, which the
API hands to the assignment's holder (GET /assignments/{id}/worlds; the worker records a world
snapshot with every frame). Unlike a person in the paper's interface, a bot sets all four control
components, gripper and turntable included, as its simulated supervisor does.

Pace: `human` waits like a person (a few seconds to take in a roll-out, then about half a second
per frame, log-normally spread), `fast` labels flat out (load tests, end-to-end tests).
Results obtained with bots are simulation results, and bot accounts are named as such.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import httpx
import numpy as np

from backend.db.models import Role
from backend.db.online import TERMINAL_RUN_STATUSES
from backend.sim.limits import CONTROL_NAMES, STEP_BOUNDS
from backend.sim.world import World
from backend.supervisors.base import Observation
from backend.supervisors.tiers import HUMAN_TIERS, Tier

log = logging.getLogger("ladder.bots")

BOT_TIERS: tuple[Tier, ...] = HUMAN_TIERS
PACES: tuple[str, ...] = ("human", "fast")
# The simulated expert's look-ahead: "full" is the supervisor's default planner; "quick" plans
# with far fewer simulated futures (tests, small machines).
EXPERT_EFFORT: dict[str, dict[str, int]] = {
    "full": {},
    "quick": {"samples": 3, "iterations": 1, "elites": 1, "horizon": 12},
}
API = "/api/v1"


def bot_username(tier: str, index: int, prefix: str | None = None) -> str:
    """`crowd-bot-1`, `expert-bot-2`, ...: bots are named as simulated people."""
    return f"{prefix or tier + '-bot'}-{index}"


@dataclass
class BotConfig:
    url: str
    tier: str
    username: str
    password: str
    pace: str = "fast"
    seed: int = 0
    expert_effort: str = "full"
    run_id: int | None = None
    until_done: bool = False  # stop once no run is left to label for
    max_assignments: int | None = None
    poll_seconds: float = 1.0
    timeout_seconds: float = 30.0

    def __post_init__(self) -> None:
        if self.tier not in BOT_TIERS:
            raise ValueError(f"a bot labels for {' or '.join(BOT_TIERS)}, not {self.tier!r}")
        if self.pace not in PACES:
            raise ValueError(f"pace is {' or '.join(PACES)}, not {self.pace!r}")
        if self.expert_effort not in EXPERT_EFFORT:
            raise ValueError(
                f"expert effort is {' or '.join(EXPERT_EFFORT)}, not {self.expert_effort!r}"
            )
        if not self.url.startswith(("http://", "https://")):
            raise ValueError(f"--url must start with http:// or https://, got {self.url!r}")
        if self.max_assignments is not None and self.max_assignments < 1:
            raise ValueError("max_assignments must be >= 1")
        if not self.poll_seconds > 0:
            raise ValueError("poll_seconds must be > 0")


@dataclass
class BotStats:
    assignments: int = 0
    labels: int = 0
    cost: float = 0.0
    conflicts: int = 0  # assignments that expired or were refused before the bot submitted
    errors: int = 0
    unseen: int = 0  # frames labelled without a world to look at (see Bot._label)
    busy_seconds: float = 0.0
    started: float = field(default_factory=time.monotonic)


class BotError(RuntimeError):
    """The server refused the bot in a way retrying will not fix (bad password, wrong role)."""


class Bot:
    """One simulated person. `run()` labels until stopped, done, or out of assignments."""

    def __init__(
        self,
        config: BotConfig,
        *,
        client: httpx.Client | None = None,
        stop: threading.Event | None = None,
        on_submit: Callable[[Bot, dict[str, Any]], None] | None = None,
    ):
        self.config = config
        self.client = client or httpx.Client(
            base_url=config.url.rstrip("/"), timeout=config.timeout_seconds
        )
        self.stop = stop or threading.Event()
        self.on_submit = on_submit
        self.stats = BotStats()
        self.rng = np.random.default_rng([config.seed, 7919])
        self._token: str | None = None
        self._supervisor = self._make_supervisor()

    def _make_supervisor(self) -> Any:
        if self.config.tier == Tier.crowd:
            from backend.supervisors.sim_crowd import SimCrowdSupervisor

            return SimCrowdSupervisor(seed=self.config.seed)
        from backend.supervisors.sim_expert import SimExpertSupervisor

        return SimExpertSupervisor(
            seed=self.config.seed, **EXPERT_EFFORT[self.config.expert_effort]
        )

    # -- HTTP ------------------------------------------------------------------------------------

    def sign_in(self) -> None:
        response = self._send(
            "POST",
            f"{API}/auth/token",
            data={"username": self.config.username, "password": self.config.password},
            auth=False,
        )
        if response.status_code != 200:
            raise BotError(
                f"{self.config.username} cannot sign in: {response.status_code} {_detail(response)}"
            )
        self._token = response.json()["access_token"]
        me = self._request("GET", f"{API}/me").json()
        if me["role"] not in (self.config.tier, Role.admin):
            raise BotError(
                f"{self.config.username} is a {me['role']} account; a {self.config.tier} bot "
                f"needs a {self.config.tier} account"
            )

    def _send(self, method: str, path: str, *, auth: bool = True, **kwargs: Any) -> httpx.Response:
        """One request, retried with backoff on network errors and 5xx/429 answers."""
        delay = 0.5
        for attempt in range(8):
            headers = dict(kwargs.pop("headers", {}) or {})
            if auth and self._token:
                headers["Authorization"] = f"Bearer {self._token}"
            try:
                response = self.client.request(method, path, headers=headers, **kwargs)
            except httpx.TransportError as exc:
                if attempt == 7 or self.stop.is_set():
                    raise
                log.warning("%s: %s %s: %s; retrying", self.config.username, method, path, exc)
            else:
                if response.status_code < 500 and response.status_code != 429:
                    return response
                if attempt == 7:
                    return response
            self.stats.errors += 1
            if self.stop.wait(delay):
                raise httpx.TransportError("stopped")
            delay = min(delay * 2, 10.0)
        raise AssertionError("unreachable")

    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        response = self._send(method, path, **kwargs)
        if response.status_code == 401:  # token expired: sign in again, once
            self.sign_in()
            response = self._send(method, path, **kwargs)
        return response

    # -- labelling ------------------------------------------------------------------------------

    def label_one(self) -> bool:
        """Lease one assignment and submit its labels; False when there is no work now."""
        params = {} if self.config.run_id is None else {"run_id": self.config.run_id}
        response = self._request("POST", f"{API}/assignments", params=params)
        if response.status_code == 204:
            return False
        if response.status_code != 201:
            raise BotError(f"asking for work: {response.status_code} {_detail(response)}")
        assignment = response.json()
        started = time.monotonic()
        worlds = self._request(
            "GET", f"{API}/assignments/{assignment['assignment_id']}/worlds"
        ).json()
        world_of = {f["frame_id"]: f["world"] for f in worlds["frames"]}
        self._think(self.rng.uniform(2.0, 5.0))  # taking in the roll-out
        labels = []
        reset = getattr(self._supervisor, "reset", None)
        if callable(reset):
            reset()
        for frame in assignment["frames"]:
            if self.stop.is_set():
                return True  # the lease runs out and someone else gets the roll-out
            image = self._frame_image(frame["image_url"])
            labels.append(
                {"frame_id": frame["frame_id"], "control": self._label(frame, image, world_of)}
            )
            self._think(float(self.rng.lognormal(math.log(0.45), 0.6)))
        self.stats.busy_seconds += time.monotonic() - started
        response = self._request(
            "POST",
            f"{API}/assignments/{assignment['assignment_id']}/labels",
            json={"labels": labels},
        )
        if response.status_code == 409:
            self.stats.conflicts += 1
            log.warning("%s: %s", self.config.username, _detail(response))
            return True
        if response.status_code not in (200, 201):
            raise BotError(f"submitting labels: {response.status_code} {_detail(response)}")
        answer = response.json()
        self.stats.assignments += 1
        self.stats.labels += int(answer["labels"])
        self.stats.cost += float(answer["cost"])
        log.info(
            "%s labelled roll-out %s of run %s: %s labels, cost %.3f",
            self.config.username,
            assignment["rollout_id"],
            assignment["run_id"],
            answer["labels"],
            answer["cost"],
        )
        if self.on_submit is not None:
            self.on_submit(self, answer)
        return True

    def _frame_image(self, url: str) -> np.ndarray:
        import cv2

        response = self._request("GET", url)
        if response.status_code != 200:
            raise BotError(f"frame {url}: {response.status_code} {_detail(response)}")
        image = cv2.imdecode(np.frombuffer(response.content, np.uint8), cv2.IMREAD_COLOR)
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)

    def _label(
        self, frame: dict[str, Any], image: np.ndarray, world_of: dict[int, Any]
    ) -> list[float]:
        snapshot = world_of.get(frame["frame_id"])
        if snapshot is None:
            # A frame without a recorded world (a roll-out stored without snapshots, or a frame
            # mixed in from elsewhere before migration ka02): a simulated person cannot see the
            # scene as the supervisor needs it, so it keeps the policy's proposal, as a hurried
            # person would. Counted in stats.unseen.
            self.stats.unseen += 1
            bounds = np.asarray(STEP_BOUNDS)
            proposal = np.asarray(frame["policy_control"], dtype=np.float64)
            control = np.clip(proposal, -bounds, bounds)
            return [float(x) for x in control]
        state = np.array([frame["state"][name] for name in CONTROL_NAMES], dtype=np.float64)
        obs = Observation(state=state, frame=image, world=World.from_snapshot(snapshot))
        control = np.asarray(self._supervisor.control(obs), dtype=np.float64)
        return [float(x) for x in control]

    def _think(self, seconds: float) -> None:
        if self.config.pace == "human":
            self.stop.wait(seconds)

    def runs_left(self) -> bool:
        """True while some run (this bot's, if it has one) may still ask for labels."""
        runs = self._request("GET", f"{API}/runs").json()
        if self.config.run_id is not None:
            runs = [r for r in runs if r["id"] == self.config.run_id]
        return any(r["status"] not in TERMINAL_RUN_STATUSES for r in runs)

    def run(self) -> BotStats:
        """Label until stopped, out of `max_assignments`, or (until_done) no run is left."""
        self.sign_in()
        while not self.stop.is_set():
            if (
                self.config.max_assignments is not None
                and self.stats.assignments >= self.config.max_assignments
            ):
                break
            if self.label_one():
                continue
            if self.config.until_done and not self.runs_left():
                break
            self.stop.wait(self.config.poll_seconds * float(self.rng.uniform(0.5, 1.5)))
        self.client.close()
        return self.stats


def _detail(response: httpx.Response) -> str:
    try:
        return str(response.json().get("detail"))
    except ValueError:
        return response.text[:200]


def ensure_accounts(
    url: str,
    admin_username: str,
    admin_password: str,
    usernames: list[str],
    password: str,
    role: str,
) -> int:
    """Create the bots' accounts through the API as an admin; existing ones are kept.

    Returns how many were created. BotError if the admin cannot sign in.
    """
    created = 0
    with httpx.Client(base_url=url.rstrip("/"), timeout=30.0) as client:
        response = client.post(
            f"{API}/auth/token", data={"username": admin_username, "password": admin_password}
        )
        if response.status_code != 200:
            raise BotError(f"admin {admin_username} cannot sign in: {_detail(response)}")
        headers = {"Authorization": f"Bearer {response.json()['access_token']}"}
        for name in usernames:
            response = client.post(
                f"{API}/users",
                json={"username": name, "password": password, "role": role},
                headers=headers,
            )
            if response.status_code == 201:
                created += 1
            elif response.status_code != 409:
                raise BotError(f"creating {name}: {response.status_code} {_detail(response)}")
    return created
