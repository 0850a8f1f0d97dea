"""The admin console as pages: people, runs (a form, the controls, a page per run), the review of
labels, the known-answer frames and an earnings export.

Server-rendered (Jinja2, no script needed): each action is an HTML form posted with the session's
CSRF token, answered by a redirect back to its page (303) or, for bad input, by the same page with
the error beside the field (422) and nothing changed. Every action calls the same data-layer
function the REST API calls (backend.db.people, .runs, .online, .reviews), so the rules are
written once; the run form's fields and their validation come from the run specification RunSpec.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from enum import Enum
from typing import Annotated, Any, get_args
from urllib.parse import urlencode

import numpy as np
from fastapi import APIRouter, Form, Path, Query, Request, status
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from pydantic import ValidationError
from sqlalchemy import func, select

from backend.api.deps import DatabaseDep, FrameStoreDep, SettingsDep
from backend.api.pages.rendering import forbidden, page_user, render, secure_headers, to_login
from backend.api.security import CSRF_FORM_FIELD, Principal, check_csrf
from backend.db.errors import Conflict, NotFound
from backend.db.frame_routes import route_counts
from backend.db.known_answers import answers_by_person, quality_scores
from backend.db.ledger import costs_by_person, costs_for_run
from backend.db.models import Frame, KnownAnswer, Role, Rollout
from backend.db.online import (
    TERMINAL_RUN_STATUSES,
    cancel_run,
    get_run_loop,
    pause_run,
    resume_run,
    set_budget,
)
from backend.db.people import (
    MAX_PASSWORD_LENGTH,
    MIN_PASSWORD_LENGTH,
    create_person,
    list_people,
    require_person,
    set_disabled,
    set_password,
)
from backend.db.policies import scores_for_run
from backend.db.reviews import (
    DECISIONS,
    rejected_by_person,
    rejected_costs,
    review_items,
    review_label,
)
from backend.db.rollouts import frames_of
from backend.db.runs import create_run, get_run, list_runs
from backend.learning.spec import RunSpec
from backend.settings import Settings
from backend.sim.camera import world_to_pixel
from backend.sim.limits import CONTROL_NAMES
from backend.sim.robot import arm_geometry
from backend.supervisors.tiers import COST_PER_DEMO, SIMULATED_TIERS, TIERS, Tier

router = APIRouter(include_in_schema=False)

CSRF = Annotated[str, Form(alias=CSRF_FORM_FIELD, max_length=256)]
RunId = Annotated[int, Path(ge=1, le=2**31 - 1)]

# Messages after an action, by a fixed key in the redirect's query (no text is echoed from it).
NOTICES = {
    "created": "Created.",
    "paused": "The run is paused: no jobs run and no labelling work is handed out.",
    "resumed": "The run goes on.",
    "cancelled": "The run is cancelled for good.",
    "budget": "The budget is set.",
    "enabled": "The account is enabled.",
    "disabled": "The account is disabled: its sessions end at once.",
    "password": "The password is set: the person's sessions end at once.",
    "reviewed": "The review is recorded.",
}


def admin_or_page(request: Request) -> Principal | Response:
    """The signed-in admin, or the page to answer instead (sign-in, or 403)."""
    user = page_user(request)
    if user is None:
        return to_login(request)
    if user.role != Role.admin:
        return forbidden(request, user, "The console is for admins.")
    return user


def admin_posting(request: Request, settings: Settings, csrf_token: str) -> Principal | Response:
    """admin_or_page for a form's action: and HTTP 403 unless the form carries the session's
    CSRF token."""
    user = admin_or_page(request)
    if not isinstance(user, Response):
        check_csrf(settings, request, csrf_token)
    return user


def back(path: str, notice: str, **params: Any) -> RedirectResponse:
    query = urlencode({"done": notice, **{k: v for k, v in params.items() if v not in (None, "")}})
    return RedirectResponse(f"{path}?{query}", status.HTTP_303_SEE_OTHER)


def not_found(request: Request, user: Principal, message: str) -> HTMLResponse:
    return render(request, "error.html", user, status_code=404, title="Not found", message=message)


# --- people ---------------------------------------------------------------------------------


@router.get("/admin/people", response_class=HTMLResponse)
def people_page(request: Request, db: DatabaseDep, done: str = "") -> Response:
    user = admin_or_page(request)
    if isinstance(user, Response):
        return user
    return _people(request, db, user, notice=NOTICES.get(done, ""))


def _people(
    request: Request,
    db: Any,
    user: Principal,
    *,
    notice: str = "",
    errors: dict[str, str] | None = None,
    row_errors: dict[str, str] | None = None,
    values: dict[str, str] | None = None,
    status_code: int = 200,
) -> HTMLResponse:
    with db.session(write=False) as session:
        people = list_people(session)
        earned: dict[str, dict[str, float]] = {}
        for c in costs_by_person(session):
            e = earned.setdefault(c.username, {"labels": 0, "cost": 0.0})
            e["labels"] += c.labels
            e["cost"] += c.cost
        quality = quality_scores(session)
        rows = [
            {
                "username": p.username,
                "role": p.role,
                "disabled": p.disabled,
                "labels": earned.get(p.username, {}).get("labels", 0),
                "earned": earned.get(p.username, {}).get("cost", 0.0),
                "quality": quality.get(p.username),
                "created_at": p.created_at,
            }
            for p in people
        ]
    return render(
        request,
        "console_people.html",
        user,
        active="people",
        status_code=status_code,
        people=rows,
        roles=tuple(Role),
        notice=notice,
        errors=errors or {},
        row_errors=row_errors or {},
        values=values or {},
        min_password=MIN_PASSWORD_LENGTH,
        max_password=MAX_PASSWORD_LENGTH,
    )


@router.post("/admin/people", response_class=HTMLResponse)
def people_create(
    request: Request,
    db: DatabaseDep,
    settings: SettingsDep,
    csrf_token: CSRF = "",
    username: Annotated[str, Form(max_length=256)] = "",
    password: Annotated[str, Form(max_length=4096)] = "",
    role: Annotated[str, Form(max_length=32)] = "",
) -> Response:
    user = admin_posting(request, settings, csrf_token)
    if isinstance(user, Response):
        return user
    errors: dict[str, str] = {}
    try:
        with db.session() as session:
            create_person(session, username, password, role, settings)
    except Conflict as exc:
        errors["username"] = str(exc)
    except ValueError as exc:
        message = str(exc)
        field = next((f for f in ("username", "password", "role") if message.startswith(f)), "")
        errors[field or "username"] = message
        if "role" in message and not field:
            errors = {"role": message}
    if errors:
        return _people(
            request,
            db,
            user,
            errors=errors,
            values={"username": username, "role": role},
            status_code=status.HTTP_422_UNPROCESSABLE_CONTENT
            if "taken" not in errors.get("username", "")
            else status.HTTP_409_CONFLICT,
        )
    return back("/admin/people", "created", who=username)


@router.post("/admin/people/{username}/disabled", response_class=HTMLResponse)
def people_disable(
    request: Request,
    db: DatabaseDep,
    settings: SettingsDep,
    username: Annotated[str, Path(max_length=64)],
    csrf_token: CSRF = "",
    disabled: Annotated[str, Form(max_length=8)] = "",
) -> Response:
    user = admin_posting(request, settings, csrf_token)
    if isinstance(user, Response):
        return user
    if disabled not in ("true", "false"):
        return _people(
            request,
            db,
            user,
            row_errors={username: "disabled must be true or false"},
            status_code=422,
        )
    try:
        with db.session() as session:
            set_disabled(session, require_person(session, username), disabled == "true")
    except NotFound as exc:
        return not_found(request, user, str(exc))
    except Conflict as exc:
        return _people(request, db, user, row_errors={username: str(exc)}, status_code=409)
    return back("/admin/people", "disabled" if disabled == "true" else "enabled", who=username)


@router.post("/admin/people/{username}/password", response_class=HTMLResponse)
def people_password(
    request: Request,
    db: DatabaseDep,
    settings: SettingsDep,
    username: Annotated[str, Path(max_length=64)],
    csrf_token: CSRF = "",
    password: Annotated[str, Form(max_length=4096)] = "",
) -> Response:
    user = admin_posting(request, settings, csrf_token)
    if isinstance(user, Response):
        return user
    try:
        with db.session() as session:
            set_password(session, require_person(session, username), password, settings)
    except NotFound as exc:
        return not_found(request, user, str(exc))
    except ValueError as exc:
        return _people(request, db, user, row_errors={username: str(exc)}, status_code=422)
    return back("/admin/people", "password", who=username)


# --- the run form, from RunSpec ---------------------------------------------------------------

# The fields shown first; the rest of RunSpec's simple fields follow under "More settings".
MAIN_FIELDS = ("name", "strategy", "budget", "epsilon", "rollouts_per_round", "max_rounds_per_tier")
# Fields the form does not offer (a dict of per-tier supervisor settings, the list of routes:
# the API takes them); the gate's and the routing's numbers are under "More settings".
NOT_IN_FORM = ("tiers", "supervisors", "routes")


@dataclass(frozen=True)
class FormField:
    name: str
    label: str
    kind: str  # "text", "number", "select", "range"
    help: str
    default: str
    choices: tuple[str, ...] = ()
    optional: bool = False
    step: str = "any"


def _field_of(name: str, info: Any) -> FormField:
    annotation = info.annotation
    args = [a for a in get_args(annotation) if a is not type(None)] or [annotation]
    base = args[0]
    optional = type(None) in get_args(annotation)
    default = None if info.is_required() else info.get_default(call_default_factory=True)
    label = name.replace("_", " ")
    help_text = info.description or ""
    if name == "clutter":  # a (lo, hi) pair, typed as "lo-hi"
        return FormField(name, label, "range", help_text + " (lo-hi)", "-".join(map(str, default)))
    if isinstance(base, type) and issubclass(base, Enum):
        choices = tuple(str(m.value) for m in base)
        return FormField(name, label, "select", help_text, _text(default), choices, optional)
    if base is bool:
        # A yes/no choice, not a checkbox: an unchecked box sends nothing, which would read as
        # "leave the default" for a client that posts the form without the field.
        return FormField(
            name, label, "select", help_text, _text(default).lower(), ("true", "false")
        )
    if base is int:
        return FormField(name, label, "number", help_text, _text(default), (), optional, "1")
    if base is float:
        return FormField(name, label, "number", help_text, _text(default), (), optional)
    return FormField(name, label, "text", help_text, _text(default), (), optional)


def _text(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, Enum):
        return str(value.value)
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def run_form_fields() -> tuple[list[FormField], list[FormField]]:
    """(main, more) fields of the run form, generated from RunSpec's fields."""
    fields = {
        name: _field_of(name, info)
        for name, info in RunSpec.model_fields.items()
        if name not in NOT_IN_FORM
    }
    main = [fields[n] for n in MAIN_FIELDS]
    more = [f for n, f in fields.items() if n not in MAIN_FIELDS]
    return main, more


def spec_from_form(form: dict[str, str]) -> tuple[RunSpec | None, dict[str, str]]:
    """The RunSpec a submitted form makes, or the errors by form field name."""
    main, more = run_form_fields()
    body: dict[str, Any] = {}
    for f in main + more:
        raw = form.get(f.name, "").strip()
        if f.kind == "range":
            if raw:
                body[f.name] = [p.strip() for p in raw.split("-", 1)] if "-" in raw else [raw, raw]
        elif raw == "":
            if f.optional:
                body[f.name] = None
            # else: left out, the specification's default applies (and name is required)
        else:
            body[f.name] = raw
    tiers = []
    tier_field: dict[int, str] = {}
    for tier in TIERS:
        demos = form.get(f"tier_{tier}_demos", "").strip()
        if not demos:
            continue
        entry: dict[str, Any] = {"tier": tier, "demos": demos}
        cost = form.get(f"tier_{tier}_cost", "").strip()
        if cost:
            entry["cost_per_demo"] = cost
        tier_field[len(tiers)] = tier
        tiers.append(entry)
    body["tiers"] = tiers
    try:
        return RunSpec.model_validate(body), {}
    except ValidationError as exc:
        errors: dict[str, str] = {}
        for e in exc.errors():
            loc = list(e["loc"])
            if loc and loc[0] == "tiers":
                if len(loc) >= 3 and isinstance(loc[1], int):
                    key = f"tier_{tier_field.get(loc[1], '')}_" + (
                        "cost" if loc[2] == "cost_per_demo" else "demos"
                    )
                else:
                    key = "tiers"
            else:
                key = str(loc[0]) if loc else "form"
            message = e["msg"].removeprefix("Value error, ")
            errors.setdefault(key, message)
        return None, errors


@router.get("/admin/runs/new", response_class=HTMLResponse)
def run_form(request: Request) -> Response:
    user = admin_or_page(request)
    if isinstance(user, Response):
        return user
    return _run_form(request, user, {}, {})


def _run_form(
    request: Request,
    user: Principal,
    values: dict[str, str],
    errors: dict[str, str],
    status_code: int = 200,
) -> HTMLResponse:
    main, more = run_form_fields()
    return render(
        request,
        "console_run_form.html",
        user,
        active="new-run",
        status_code=status_code,
        main=main,
        more=more,
        tiers=[
            {"tier": t, "default_cost": COST_PER_DEMO[t], "simulated": t in SIMULATED_TIERS}
            for t in TIERS
        ],
        values=values,
        errors=errors,
        more_has_error=any(f.name in errors for f in more),
    )


@router.post("/admin/runs", response_class=HTMLResponse)
async def run_create(request: Request, db: DatabaseDep, settings: SettingsDep) -> Response:
    user = admin_or_page(request)
    if isinstance(user, Response):
        return user
    form = await request.form(max_fields=200, max_part_size=64 * 1024)
    values = {k: str(v)[:2000] for k, v in form.items() if isinstance(v, str)}
    check_csrf(settings, request, values.get(CSRF_FORM_FIELD))
    spec, errors = spec_from_form(values)
    if spec is None:
        return _run_form(request, user, values, errors, status.HTTP_422_UNPROCESSABLE_CONTENT)

    def create() -> int:
        with db.session() as session:
            return create_run(session, spec).id

    import anyio.to_thread

    run_id = await anyio.to_thread.run_sync(create)
    return back(f"/admin/runs/{run_id}", "created")


# --- a run's page and its controls --------------------------------------------------------------


@router.get("/admin/runs/{run_id}", response_class=HTMLResponse)
def run_page(request: Request, db: DatabaseDep, run_id: RunId, done: str = "") -> Response:
    user = admin_or_page(request)
    if isinstance(user, Response):
        return user
    return _run_page(request, db, user, run_id, notice=NOTICES.get(done, ""))


def _run_page(
    request: Request,
    db: Any,
    user: Principal,
    run_id: int,
    *,
    notice: str = "",
    error: str = "",
    budget_error: str = "",
    budget_value: str | None = None,
    status_code: int = 200,
) -> HTMLResponse:
    with db.session(write=False) as session:
        try:
            run = get_run(session, run_id)
        except NotFound as exc:
            return not_found(request, user, str(exc))
        costs = costs_for_run(session, run_id)
        rejected = rejected_costs(session, run_id)
        scores = scores_for_run(session, run_id)
        loop = get_run_loop(session, run_id)
        state = loop.dagger_state if loop is not None else {}
        plan = loop.plan if loop is not None else None
        rollouts = list(
            session.scalars(
                select(Rollout)
                .where(Rollout.run_id == run_id)
                .order_by(Rollout.id.desc())
                .limit(24)
            )
        )
        frame_counts = dict(
            session.execute(
                select(Frame.rollout_id, func.count())
                .where(Frame.rollout_id.in_([r.id for r in rollouts]))
                .group_by(Frame.rollout_id)
            ).all()
        )
        rollout_total = session.scalar(
            select(func.count()).select_from(Rollout).where(Rollout.run_id == run_id)
        )
        first_charge, last_charge = _charge_span(session, run_id)
        timeline = _timeline(run, scores, state, first_charge, last_charge)
        context = dict(
            run=run,
            costs=costs,
            rejected=rejected,
            rejected_total=sum(r.cost for r in rejected.values()),
            scores=scores,
            rounds=state.get("history", []),
            stopped=state.get("stopped"),
            in_flight=None
            if plan is None
            else {"tier": plan["tier"], "round": plan["round"], "demos": len(plan["rollouts"])},
            rollouts=[{"row": r, "frames": int(frame_counts.get(r.id, 0))} for r in rollouts],
            rollout_total=int(rollout_total or 0),
            timeline=timeline,
            finished=run.status in TERMINAL_RUN_STATUSES,
            tiers_in_run=[t["tier"] for t in run.tiers],
            simulated=SIMULATED_TIERS,
            per_state=_per_state(session, run, state.get("history", [])),
        )
    return render(
        request,
        "console_run.html",
        user,
        active="runs",
        status_code=status_code,
        notice=notice,
        error=error,
        budget_error=budget_error,
        budget_value=budget_value
        if budget_value is not None
        else ("" if context["run"].budget is None else f"{context['run'].budget:g}"),
        **context,
    )


def _per_state(session: Any, run: Any, rounds: list[dict[str, Any]]) -> dict[str, Any] | None:
    """A per-state run's states per tier (frame_routes) and its routing's errors, pooled over
    the rounds' audited states (each scored before the models learnt from it)."""
    counts = route_counts(session, run.id)
    if counts is None:
        return None
    pairs: dict[str, dict[str, int]] = {}
    for r in rounds:
        for pair in (r.get("routing") or {}).get("pairs") or []:
            pooled = pairs.setdefault(pair["pair"], dict.fromkeys(_PAIR_COUNTS, 0))
            for key in _PAIR_COUNTS:
                pooled[key] += int(pair[key])
    tiers = [*(run.options or {}).get("routes", []), *(t["tier"] for t in run.tiers)]
    return {**counts, "tiers": tiers, "pairs": pairs}


_PAIR_COUNTS = ("positives", "negatives", "misses", "false_alarms")


def _charge_span(session: Any, run_id: int) -> tuple[Any, Any]:
    from backend.db.models import CostEntry

    return session.execute(
        select(func.min(CostEntry.created_at), func.max(CostEntry.created_at)).where(
            CostEntry.run_id == run_id
        )
    ).one()


def _timeline(run: Any, scores: list, state: dict, first: Any, last: Any) -> list[dict[str, Any]]:
    """The run's events in time order: created, first and latest charge, each evaluation,
    moves up the hierarchy (from the rounds' history, placed after their round's evaluation)."""
    events: list[dict[str, Any]] = [{"at": run.created_at, "what": "created"}]
    if first is not None:
        events.append({"at": first, "what": "first label charged"})
    advances = {
        (r["tier"], r["round"]): r["advance"] for r in state.get("history", []) if r.get("advance")
    }
    for e in scores:
        what = f"policy v{e.policy_version} ({e.tier}, round {e.round}) scored {e.score:.2f} / 2"
        if (e.tier, e.round) in advances:
            what += f"; moved up: {advances[(e.tier, e.round)]}"
        events.append({"at": e.created_at, "what": what})
    if last is not None and last != first:
        events.append({"at": last, "what": "latest label charged"})
    events.sort(key=lambda e: e["at"])
    # The run row's last change may predate the latest charge (charges do not touch it).
    latest = max(run.updated_at, events[-1]["at"])
    events.append({"at": latest, "what": f"now {run.status.replace('_', ' ')}"})
    return events


def _run_action(
    request: Request, db: Any, settings: Any, run_id: int, csrf: str, act: Any, notice: str
) -> Response:
    user = admin_posting(request, settings, csrf)
    if isinstance(user, Response):
        return user
    try:
        with db.session() as session:
            act(session, run_id)
    except NotFound as exc:
        return not_found(request, user, str(exc))
    except Conflict as exc:
        return _run_page(request, db, user, run_id, error=str(exc), status_code=409)
    return back(f"/admin/runs/{run_id}", notice)


@router.post("/admin/runs/{run_id}/pause", response_class=HTMLResponse)
def run_pause(
    request: Request, db: DatabaseDep, settings: SettingsDep, run_id: RunId, csrf_token: CSRF = ""
) -> Response:
    return _run_action(request, db, settings, run_id, csrf_token, pause_run, "paused")


@router.post("/admin/runs/{run_id}/resume", response_class=HTMLResponse)
def run_resume(
    request: Request, db: DatabaseDep, settings: SettingsDep, run_id: RunId, csrf_token: CSRF = ""
) -> Response:
    return _run_action(request, db, settings, run_id, csrf_token, resume_run, "resumed")


@router.post("/admin/runs/{run_id}/cancel", response_class=HTMLResponse)
def run_cancel(
    request: Request, db: DatabaseDep, settings: SettingsDep, run_id: RunId, csrf_token: CSRF = ""
) -> Response:
    return _run_action(request, db, settings, run_id, csrf_token, cancel_run, "cancelled")


@router.post("/admin/runs/{run_id}/budget", response_class=HTMLResponse)
def run_budget(
    request: Request,
    db: DatabaseDep,
    settings: SettingsDep,
    run_id: RunId,
    csrf_token: CSRF = "",
    budget: Annotated[str, Form(max_length=64)] = "",
) -> Response:
    user = admin_posting(request, settings, csrf_token)
    if isinstance(user, Response):
        return user
    raw = budget.strip()
    value: float | None = None
    if raw:
        try:
            value = float(raw)
        except ValueError:
            value = math.nan
        # The bounds are the run specification's own (RunSpec.budget), checked by it.
        try:
            RunSpec.model_validate(
                {"name": "x", "tiers": [{"tier": Tier.expert, "demos": 1}], "budget": value}
            )
        except ValidationError as exc:
            message = exc.errors()[0]["msg"] if raw and value == value else "must be a number"
            return _run_page(
                request,
                db,
                user,
                run_id,
                budget_error=f"budget {message}",
                budget_value=raw,
                status_code=422,
            )
    return _run_action(
        request,
        db,
        settings,
        run_id,
        csrf_token,
        lambda session, rid: set_budget(session, rid, value),
        "budget",
    )


@router.get("/admin/rollouts/{rollout_id}.gif")
def rollout_gif(
    request: Request,
    db: DatabaseDep,
    store: FrameStoreDep,
    rollout_id: Annotated[int, Path(ge=1, le=2**31 - 1)],
) -> Response:
    """A roll-out's frames as an animated GIF (10 frames a second), for the run page."""
    user = admin_or_page(request)
    if isinstance(user, Response):
        return user
    from PIL import Image

    with db.session(write=False) as session:
        if session.get(Rollout, rollout_id) is None:
            return not_found(request, user, f"no roll-out {rollout_id}")
        keys = [f.image_key for f in frames_of(session, rollout_id)]
    if not keys:
        return not_found(request, user, f"roll-out {rollout_id} has no frames")
    images = [Image.fromarray(store.read_image(k)) for k in keys]
    out = io.BytesIO()
    images[0].save(out, format="GIF", save_all=True, append_images=images[1:], duration=100, loop=0)
    response = Response(out.getvalue(), media_type="image/gif")
    response.headers["Cache-Control"] = "private, max-age=3600"  # a roll-out's frames never change
    return response


# --- review -------------------------------------------------------------------------------------

REVIEW_FILTERS = ("unreviewed", *DECISIONS)


def _svg_points(polygon: np.ndarray) -> str:
    return " ".join(f"{u:.1f},{v:.1f}" for u, v in world_to_pixel(polygon))


def arm_outline(state: list[float]) -> dict[str, Any]:
    """The arm's outline in frame pixels (SVG points): shaft, palm, fingers, and its tip."""
    g = arm_geometry(np.asarray(state, dtype=np.float64))
    tip = world_to_pixel(g["gripper_centre"])
    return {
        "parts": [_svg_points(g["shaft"]), _svg_points(g["palm"])]
        + [_svg_points(f) for f in g["fingers"]],
        "tip": (round(float(tip[0]), 1), round(float(tip[1]), 1)),
    }


def zoom_box(states: list[list[float]], pad: float = 10.0, least: float = 60.0) -> str:
    """An SVG viewBox (square, in frame pixels) around the gripper of each state: the arm fills a
    small part of the frame and a full step of extension is a few pixels, so the review shows
    this close-up beside the whole frame."""
    points = []
    for state in states:
        g = arm_geometry(np.asarray(state, dtype=np.float64))
        points.extend(world_to_pixel(np.concatenate([g["palm"], *g["fingers"]])))
    p = np.asarray(points)
    lo, hi = p.min(axis=0) - pad, p.max(axis=0) + pad
    side = max(float((hi - lo).max()), least)
    centre = (lo + hi) / 2
    x, y = centre - side / 2
    return f"{x:.1f} {y:.1f} {side:.1f} {side:.1f}"


def _after(state: list[float], control: list[float]) -> list[float]:
    return [s + c for s, c in zip(state, control, strict=True)]


def describe(control: list[float]) -> dict[str, str]:
    return {
        "rotation": f"{math.degrees(control[0]):+.1f}°",
        "extension": f"{control[1] * 1000:+.1f} mm",
        "gripper": f"{control[2] * 1000:+.1f} mm",
        "turntable": f"{math.degrees(control[3]):+.1f}°",
    }


@router.get("/admin/review", response_class=HTMLResponse)
def review_page(
    request: Request,
    db: DatabaseDep,
    run: Annotated[int | None, Query(ge=1, le=2**31 - 1)] = None,
    labeller: Annotated[str, Query(max_length=64)] = "",
    show: Annotated[str, Query(max_length=16)] = "unreviewed",
    before: Annotated[int | None, Query(ge=1, le=2**31 - 1)] = None,
    done: str = "",
) -> Response:
    user = admin_or_page(request)
    if isinstance(user, Response):
        return user
    show = show if show in (*REVIEW_FILTERS, "all") else "unreviewed"
    page_size = 12
    with db.session(write=False) as session:
        items = review_items(
            session,
            run_id=run,
            labeller=labeller or None,
            decision=None if show == "all" else show,
            before_id=before,
            limit=page_size + 1,
        )
        runs = list_runs(session)
    more = len(items) > page_size
    items = items[:page_size]
    shown = [
        {
            "item": it,
            "policy": arm_outline(_after(it.state, it.policy_control)),
            "label": arm_outline(_after(it.state, it.control)),
            "now": arm_outline(it.state),
            "zoom": zoom_box(
                [it.state, _after(it.state, it.policy_control), _after(it.state, it.control)]
            ),
            "policy_text": describe(it.policy_control),
            "label_text": describe(it.control),
        }
        for it in items
    ]
    filters = {"run": run or "", "labeller": labeller, "show": show}
    next_query = urlencode({**filters, "before": items[-1].label_id}) if more and items else ""
    return render(
        request,
        "console_review.html",
        user,
        active="review",
        items=shown,
        runs=runs,
        filters=filters,
        filter_query=urlencode({**filters, **({"before": before} if before else {})}),
        next_query=next_query,
        choices=("unreviewed", "approved", "rejected", "all"),
        notice=NOTICES.get(done, ""),
        control_names=CONTROL_NAMES,
    )


@router.post("/admin/review/{label_id}", response_class=HTMLResponse)
def review_post(
    request: Request,
    db: DatabaseDep,
    settings: SettingsDep,
    label_id: Annotated[int, Path(ge=1, le=2**63 - 1)],
    csrf_token: CSRF = "",
    decision: Annotated[str, Form(max_length=16)] = "",
    back_to: Annotated[str, Form(max_length=512)] = "",
) -> Response:
    user = admin_posting(request, settings, csrf_token)
    if isinstance(user, Response):
        return user
    if decision not in DECISIONS:
        return render(
            request,
            "error.html",
            user,
            status_code=422,
            title="Not a decision",
            message=f"decision must be one of {', '.join(DECISIONS)}",
        )
    try:
        with db.session() as session:
            review_label(session, label_id, decision, user.id)
    except NotFound as exc:
        return not_found(request, user, str(exc))
    # Back to the same filters (only the known query keys, so no open redirect).
    from urllib.parse import parse_qsl

    kept = {k: v for k, v in parse_qsl(back_to) if k in ("run", "labeller", "show", "before")}
    return back("/admin/review", "reviewed", **kept)


# --- known answers ---------------------------------------------------------------------------


@router.get("/admin/known-answers", response_class=HTMLResponse)
def known_answers_page(request: Request, db: DatabaseDep) -> Response:
    user = admin_or_page(request)
    if isinstance(user, Response):
        return user
    with db.session(write=False) as session:
        answers = list(session.scalars(select(KnownAnswer).order_by(KnownAnswer.id)))
        by_answer = answers_by_person(session)
        quality = sorted(quality_scores(session).values(), key=lambda q: q.username)
    return render(
        request,
        "console_known_answers.html",
        user,
        active="known-answers",
        answers=[
            {
                "answer": a,
                "text": describe(list(a.expert_control)),
                "people": by_answer.get(a.id, []),
            }
            for a in answers
        ],
        quality=quality,
    )


# --- earnings -------------------------------------------------------------------------------


@router.get("/admin/earnings.csv")
def earnings_csv(request: Request, db: DatabaseDep) -> Response:
    """Per person and tier: labels, demonstrations, earned (the ledger), rejected labels and
    their cost (marked by review, still in the ledger). Cost units are the paper's."""
    user = admin_or_page(request)
    if isinstance(user, Response):
        return user
    with db.session(write=False) as session:
        costs = costs_by_person(session)
        rejected = rejected_by_person(session)
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(
        [
            "username",
            "role",
            "tier",
            "labels",
            "demos",
            "earned",
            "rejected_labels",
            "rejected_cost",
        ]
    )
    for c in costs:
        r = rejected.get((c.username, c.tier))
        writer.writerow(
            [
                _csv_safe(c.username),
                c.role,
                c.tier,
                c.labels,
                c.demos,
                f"{c.cost:.6f}",
                r.labels if r else 0,
                f"{r.cost:.6f}" if r else f"{0:.6f}",
            ]
        )
    response = Response(out.getvalue(), media_type="text/csv; charset=utf-8")
    response.headers["Content-Disposition"] = 'attachment; filename="earnings.csv"'
    return secure_headers(response)


def _csv_safe(text: str) -> str:
    """A cell a spreadsheet will not run as a formula (=, +, -, @ first)."""
    return "'" + text if text[:1] in ("=", "+", "-", "@") else text
