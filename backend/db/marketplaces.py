"""Crowd marketplaces: Amazon Mechanical Turk (ExternalQuestion) and Prolific (a study URL).

A marketplace opens the labelling page with its own parameters (MTurk: assignmentId, hitId,
workerId, turkSubmitTo; Prolific: PROLIFIC_PID, STUDY_ID, SESSION_ID). `parse_request` checks
them (ids in the format the marketplace uses, turkSubmitTo one of MTurk's hosts) and says why
when they are not; nothing is leased for a refused request, nor for MTurk's preview
(assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE).

The worker is a crowd person bound to their marketplace id (`MarketplaceWorker`, one account per
(marketplace, worker id), no password), and each visit is a `MarketplaceSession`: one MTurk
assignment or one Prolific session, for one run, bound to the one Ladder assignment (roll-out)
it labels. MTurk hands an assignment id to another worker when the first returns it, so a
session is keyed by (marketplace, external id, person). The payment files (`payment_rows`) are
read from the cost ledger per session, less the labels an admin rejected (backend.db.reviews).
"""

from __future__ import annotations

import hashlib
import hmac
import re
from dataclasses import dataclass
from decimal import ROUND_HALF_UP, Decimal
from urllib.parse import urlsplit

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend.db.base import utcnow
from backend.db.errors import Conflict, NotFound
from backend.db.models import (
    Assignment,
    CostEntry,
    Label,
    LabelReview,
    MarketplaceRunSettings,
    MarketplaceSession,
    MarketplaceWorker,
    Person,
    Run,
)
from backend.db.people import get_person_by_username

MARKETPLACES: tuple[str, ...] = ("mturk", "prolific")
# MTurk's preview: the worker has not accepted the HIT yet.
MTURK_PREVIEW = "ASSIGNMENT_ID_NOT_AVAILABLE"
# MTurk's ids are upper-case letters and digits, 1-64 long (its API's EntityId), and worker ids
# start with A. Prolific's are 24 lower-case hexadecimal digits (MongoDB object ids).
MTURK_ID = re.compile(r"[A-Z0-9]{1,64}")
MTURK_WORKER_ID = re.compile(r"A[A-Z0-9]{1,63}")
PROLIFIC_ID = re.compile(r"[0-9a-f]{24}")
COMPLETION_CODE = re.compile(r"[A-Za-z0-9_-]{1,64}")
# Where MTurk's frame posts results back: its live and sandbox sites (turkSubmitTo).
MTURK_SUBMIT_ORIGINS: tuple[str, ...] = ("https://www.mturk.com", "https://workersandbox.mturk.com")
# The sites that frame an ExternalQuestion (the worker's and the requester's, live and sandbox).
MTURK_FRAME_ORIGINS: tuple[str, ...] = (
    *MTURK_SUBMIT_ORIGINS,
    "https://worker.mturk.com",
    "https://requester.mturk.com",
    "https://requestersandbox.mturk.com",
)
MTURK_SUBMIT_PATH = "/mturk/externalSubmit"
PROLIFIC_COMPLETE_URL = "https://app.prolific.com/submissions/complete"
EXTERNAL_QUESTION_NS = (
    "http://mechanicalturk.amazonaws.com/AWSMechanicalTurkDataSchemas/2006-07-14/"
    "ExternalQuestion.xsd"
)
# MTurk's limits on an ExternalQuestion's frame (pixels); 0 lets the frame take the window.
MAX_FRAME_HEIGHT = 10_000
# The crowd tier: marketplace workers label as crowd people.
CROWD_ROLE = "crowd"
UNUSABLE_PASSWORD = "!marketplace: no password"  # never a valid argon2 hash: no sign-in by it


# --- the page's parameters ----------------------------------------------------------------------

MTURK_PARAMS = ("assignmentId", "hitId", "workerId", "turkSubmitTo")
PROLIFIC_PARAMS = ("PROLIFIC_PID", "STUDY_ID", "SESSION_ID")


class Refused(ValueError):
    """A marketplace request that cannot be served: its message says why, for the worker."""


@dataclass(frozen=True)
class MarketplaceRequest:
    marketplace: str
    run_id: int
    external_id: str  # MTurk's assignmentId (MTURK_PREVIEW in preview), Prolific's SESSION_ID
    study_id: str  # hitId / STUDY_ID
    worker_id: str | None  # None only in MTurk's preview
    submit_to: str | None  # MTurk: the origin to post the results back to

    @property
    def preview(self) -> bool:
        return self.marketplace == "mturk" and self.external_id == MTURK_PREVIEW


def marketplace_of(params: dict[str, str]) -> str | None:
    """Which marketplace's parameters a query holds (None: none; the page is the usual one)."""
    if any(name in params for name in MTURK_PARAMS):
        return "mturk"
    if any(name in params for name in PROLIFIC_PARAMS):
        return "prolific"
    return None


def submit_origin(value: str, extra_origins: tuple[str, ...] = ()) -> str:
    """The origin of a turkSubmitTo, if it is one of MTurk's (or a stand-in the settings allow);
    Refused otherwise."""
    allowed = MTURK_SUBMIT_ORIGINS + extra_origins
    try:
        parts = urlsplit(value.strip())
    except ValueError:  # e.g. an unbalanced [ of an IPv6 host
        parts = urlsplit("")
    ok = (
        parts.scheme in ("https", "http")
        and parts.hostname is not None
        and not parts.username
        and not parts.password
        and parts.path in ("", "/")
        and not parts.query
        and not parts.fragment
    )
    origin = f"{parts.scheme}://{parts.netloc}".lower() if ok else ""
    if origin not in allowed:
        raise Refused(
            f"turkSubmitTo {value[:100]!r} is not one of MTurk's sites "
            f"({', '.join(MTURK_SUBMIT_ORIGINS)}), so results could not be sent back to MTurk"
        )
    return origin


def _one(params: dict[str, str], name: str, pattern: re.Pattern[str], what: str) -> str:
    value = params.get(name)
    if value is None or value == "":
        raise Refused(f"the marketplace's link is missing {name}")
    if not pattern.fullmatch(value):
        raise Refused(f"{name} {value[:80]!r} is not {what}")
    return value


def parse_request(
    params: dict[str, str], extra_submit_origins: tuple[str, ...] = ()
) -> MarketplaceRequest:
    """The marketplace request in a page's query parameters; Refused, saying why, if any is
    missing or not in the format the marketplace uses. `run` names the run (the link Ladder
    made: `ladder marketplace mturk-question`, or the Prolific study URL)."""
    marketplace = marketplace_of(params)
    if marketplace is None:
        raise Refused("this link has no marketplace parameters")
    run = params.get("run", "")
    if not re.fullmatch(r"[1-9][0-9]{0,9}", run) or int(run) > 2**31 - 1:
        raise Refused(f"the link names no run (run={run[:20]!r}); ask the requester for a new one")
    run_id = int(run)
    if marketplace == "mturk":
        assignment_id = params.get("assignmentId") or ""
        hit_id = _one(params, "hitId", MTURK_ID, "an MTurk HIT id")
        given = params.get("turkSubmitTo")
        submit_to = submit_origin(given, extra_submit_origins) if given else None
        if assignment_id == MTURK_PREVIEW:
            return MarketplaceRequest("mturk", run_id, MTURK_PREVIEW, hit_id, None, submit_to)
        assignment_id = _one(params, "assignmentId", MTURK_ID, "an MTurk assignment id")
        worker_id = _one(params, "workerId", MTURK_WORKER_ID, "an MTurk worker id")
        if submit_to is None:
            raise Refused("the marketplace's link is missing turkSubmitTo")
        return MarketplaceRequest("mturk", run_id, assignment_id, hit_id, worker_id, submit_to)
    pid = _one(params, "PROLIFIC_PID", PROLIFIC_ID, "a Prolific participant id")
    study = _one(params, "STUDY_ID", PROLIFIC_ID, "a Prolific study id")
    session = _one(params, "SESSION_ID", PROLIFIC_ID, "a Prolific session id")
    return MarketplaceRequest("prolific", run_id, session, study, pid, None)


def check_run(session: Session, run_id: int) -> Run:
    """The run a marketplace link names, if it takes crowd labels; Refused otherwise."""
    run = session.get(Run, run_id)
    if run is None:
        raise Refused(f"there is no run {run_id}; ask the requester for a new link")
    if not any(entry["tier"] == "crowd" for entry in run.tiers):
        raise Refused(f"run {run_id} takes no crowd labels")
    return run


# --- accounts and sessions ----------------------------------------------------------------------


def _username(marketplace: str, worker_id: str, attempt: int) -> str:
    base = f"{marketplace}.{worker_id}"
    if len(base) > 60:
        base = f"{marketplace}.{hashlib.sha256(worker_id.encode()).hexdigest()[:40]}"
    return base if attempt == 0 else f"{base[:58]}-{attempt}"


def marketplace_person(session: Session, marketplace: str, worker_id: str) -> Person:
    """The crowd person bound to this marketplace worker, created on their first visit (no
    password: they sign in only through the marketplace's link). Call in a write session."""
    found = session.scalars(
        select(Person)
        .join(MarketplaceWorker, MarketplaceWorker.person_id == Person.id)
        .where(
            MarketplaceWorker.marketplace == marketplace, MarketplaceWorker.worker_id == worker_id
        )
    ).first()
    if found is not None:
        return found
    for attempt in range(20):
        name = _username(marketplace, worker_id, attempt)
        if get_person_by_username(session, name) is not None:
            continue  # an account of that name that is someone else's
        try:
            with session.begin_nested():
                person = Person(username=name, role=CROWD_ROLE, password_hash=UNUSABLE_PASSWORD)
                session.add(person)
                session.flush()
                session.add(
                    MarketplaceWorker(
                        marketplace=marketplace, worker_id=worker_id, person_id=person.id
                    )
                )
                session.flush()
            return person
        except IntegrityError:  # the same worker's first visit in two tabs at once
            again = session.scalars(
                select(Person)
                .join(MarketplaceWorker, MarketplaceWorker.person_id == Person.id)
                .where(
                    MarketplaceWorker.marketplace == marketplace,
                    MarketplaceWorker.worker_id == worker_id,
                )
            ).first()
            if again is not None:
                return again
    raise Conflict(f"no free account name for {marketplace} worker {worker_id}")


def open_session(
    session: Session, request: MarketplaceRequest, person: Person
) -> MarketplaceSession:
    """The marketplace session of this request (made on the first visit). Refused if the same
    external id was opened for another run or HIT (a forged or edited link)."""
    found = session.scalars(
        select(MarketplaceSession).where(
            MarketplaceSession.marketplace == request.marketplace,
            MarketplaceSession.external_id == request.external_id,
            MarketplaceSession.person_id == person.id,
        )
    ).first()
    if found is not None:
        if found.run_id != request.run_id or found.study_id != request.study_id:
            what = "assignment" if request.marketplace == "mturk" else "session"
            raise Refused(
                f"this {request.marketplace} {what} was opened for run {found.run_id} "
                f"({found.study_id}); the link was changed since"
            )
        if request.submit_to and found.submit_to != request.submit_to:
            found.submit_to = request.submit_to
        return found
    made = MarketplaceSession(
        marketplace=request.marketplace,
        external_id=request.external_id,
        study_id=request.study_id,
        person_id=person.id,
        run_id=request.run_id,
        submit_to=request.submit_to,
    )
    try:
        with session.begin_nested():
            session.add(made)
            session.flush()
    except IntegrityError:  # the same visit in two tabs at once
        return open_session(session, request, person)
    return made


def session_of(session: Session, session_id: int, person_id: int) -> MarketplaceSession:
    """One of this person's marketplace sessions; NotFound otherwise (someone else's too)."""
    found = session.get(MarketplaceSession, session_id)
    if found is None or found.person_id != person_id:
        raise NotFound(f"no marketplace session {session_id} of yours")
    return found


def submitted_assignment(session: Session, found: MarketplaceSession) -> Assignment | None:
    """The session's Ladder assignment if its labels are in (the session's work is done)."""
    if found.assignment_id is None:
        return None
    assignment = session.get(Assignment, found.assignment_id)
    return assignment if assignment is not None and assignment.status == "submitted" else None


def bind_assignment(session: Session, found: MarketplaceSession, assignment_id: str) -> None:
    """Record the Ladder assignment the session's page leased. Conflict once the session's work
    is submitted (one roll-out per MTurk assignment or Prolific session)."""
    if found.assignment_id == assignment_id:
        return
    if submitted_assignment(session, found) is not None:
        raise Conflict(
            f"this {found.marketplace} session's roll-out is submitted already; "
            "send it back to the marketplace"
        )
    other = session.scalars(
        select(MarketplaceSession).where(MarketplaceSession.assignment_id == assignment_id)
    ).first()
    if other is not None and other.id != found.id:
        other.assignment_id = None  # resumed under another HIT of the same worker: it moves
        session.flush()
    found.assignment_id = assignment_id
    session.flush()


def complete_session(session: Session, found: MarketplaceSession) -> Assignment:
    """Mark the session done once its roll-out is submitted (idempotent); Conflict before."""
    assignment = submitted_assignment(session, found)
    if assignment is None:
        raise Conflict("this session's roll-out is not submitted yet")
    if found.completed_at is None:
        found.completed_at = utcnow()
        session.flush()
    return assignment


def receipt(secret: str, found: MarketplaceSession) -> str:
    """A check the requester can recompute (`ladder marketplace payments` does): results posted
    to MTurk without a submission in Ladder carry none that matches."""
    message = f"{found.marketplace}:{found.external_id}:{found.assignment_id}".encode()
    return hmac.new(secret.encode(), b"receipt:" + message, hashlib.sha256).hexdigest()[:20]


# --- completion codes -------------------------------------------------------------------------


def check_completion_code(code: str) -> str:
    if not COMPLETION_CODE.fullmatch(code):
        raise ValueError(
            f"a Prolific completion code is 1-64 letters, digits, _ or -, got {code[:80]!r}"
        )
    return code


def set_completion_code(session: Session, run_id: int, code: str | None) -> None:
    """Set (None: clear) a run's own Prolific completion code. ValueError for a bad code,
    NotFound for an unknown run."""
    if session.get(Run, run_id) is None:
        raise NotFound(f"no run {run_id}")
    if code is not None:
        check_completion_code(code)
    row = session.get(MarketplaceRunSettings, run_id)
    if row is None:
        session.add(MarketplaceRunSettings(run_id=run_id, prolific_completion_code=code))
    else:
        row.prolific_completion_code = code
    session.flush()


def completion_code(session: Session, run_id: int, default: str | None) -> str | None:
    """The run's Prolific completion code, else `default` (the process's setting)."""
    row = session.get(MarketplaceRunSettings, run_id)
    if row is not None and row.prolific_completion_code:
        return row.prolific_completion_code
    return default


def prolific_redirect(code: str) -> str:
    return f"{PROLIFIC_COMPLETE_URL}?cc={code}"


# --- ExternalQuestion and payments ------------------------------------------------------------


def external_question_xml(page_url: str, frame_height: int) -> str:
    """An MTurk ExternalQuestion (its 2006-07-14 schema): the page's https URL and the frame's
    height in pixels. MTurk appends assignmentId, hitId, turkSubmitTo and workerId to the URL."""
    from xml.sax.saxutils import escape

    parts = urlsplit(page_url)
    if parts.scheme != "https" or not parts.hostname:
        raise ValueError(f"MTurk shows only https pages in its frame; got {page_url[:200]!r}")
    if not 0 <= frame_height <= MAX_FRAME_HEIGHT:
        raise ValueError(f"--frame-height must be 0-{MAX_FRAME_HEIGHT} pixels, got {frame_height}")
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        f'<ExternalQuestion xmlns="{EXTERNAL_QUESTION_NS}">\n'
        f"  <ExternalURL>{escape(page_url)}</ExternalURL>\n"
        f"  <FrameHeight>{frame_height}</FrameHeight>\n"
        "</ExternalQuestion>\n"
    )


@dataclass(frozen=True)
class Payment:
    marketplace: str
    worker_id: str
    external_id: str  # MTurk assignment id / Prolific session id
    study_id: str
    assignment_id: str  # Ladder's
    labels: int  # approved labels paid for
    cost: float  # cost units: the ledger's charge less rejected labels


def payment_rows(
    session: Session, run_id: int, marketplace: str, *, approved_only: bool = False
) -> list[Payment]:
    """What each completed marketplace session of a run earned, from the cost ledger: the
    charges of its assignment less the labels an admin rejected (with `approved_only`: only the
    labels an admin approved). Sessions that earned nothing are left out."""
    if marketplace not in MARKETPLACES:
        raise ValueError(f"marketplace must be one of {', '.join(MARKETPLACES)}")
    if session.get(Run, run_id) is None:
        raise NotFound(f"no run {run_id}")
    charged = (
        select(CostEntry.assignment_id, func.sum(CostEntry.amount).label("amount"))
        .where(CostEntry.run_id == run_id, CostEntry.assignment_id.is_not(None))
        .group_by(CostEntry.assignment_id)
        .subquery()
    )
    label_counts = (
        select(
            Label.assignment_id,
            func.count().label("labels"),
            func.coalesce(
                func.sum(Label.cost).filter(LabelReview.decision == "rejected"), 0.0
            ).label("rejected_cost"),
            func.count().filter(LabelReview.decision == "rejected").label("rejected"),
            func.coalesce(
                func.sum(Label.cost).filter(LabelReview.decision == "approved"), 0.0
            ).label("approved_cost"),
            func.count().filter(LabelReview.decision == "approved").label("approved"),
        )
        .outerjoin(LabelReview, LabelReview.label_id == Label.id)
        .where(Label.run_id == run_id, Label.assignment_id.is_not(None))
        .group_by(Label.assignment_id)
        .subquery()
    )
    rows = session.execute(
        select(
            MarketplaceWorker.worker_id,
            MarketplaceSession.external_id,
            MarketplaceSession.study_id,
            MarketplaceSession.assignment_id,
            charged.c.amount,
            label_counts.c.labels,
            label_counts.c.rejected_cost,
            label_counts.c.rejected,
            label_counts.c.approved_cost,
            label_counts.c.approved,
        )
        .join(MarketplaceWorker, MarketplaceWorker.person_id == MarketplaceSession.person_id)
        .join(Assignment, Assignment.id == MarketplaceSession.assignment_id)
        .join(charged, charged.c.assignment_id == MarketplaceSession.assignment_id)
        .outerjoin(label_counts, label_counts.c.assignment_id == MarketplaceSession.assignment_id)
        .where(
            MarketplaceSession.run_id == run_id,
            MarketplaceSession.marketplace == marketplace,
            MarketplaceWorker.marketplace == marketplace,
            Assignment.status == "submitted",
        )
        .order_by(MarketplaceSession.id)
    )
    out = []
    for worker, external, study, assignment, amount, n, rej_cost, rej, ok_cost, ok in rows:
        if approved_only:
            labels, cost = int(ok or 0), float(ok_cost or 0.0)
        else:
            labels, cost = (
                int(n or 0) - int(rej or 0),
                float(amount or 0.0) - float(rej_cost or 0.0),
            )
        if labels > 0 and cost > 1e-12:
            out.append(Payment(marketplace, worker, external, study, assignment, labels, cost))
    return out


def money(cost: float, rate: Decimal) -> Decimal:
    """Cost units at `rate` (money per cost unit), to the cent, half up."""
    return (Decimal(repr(cost)) * rate).quantize(Decimal("0.01"), rounding=ROUND_HALF_UP)
