"""`ladder marketplace`: a run on Amazon Mechanical Turk or Prolific (docs/marketplaces.md).

- `mturk-question --run N`: the ExternalQuestion XML of a HIT whose frame is the run's
  labelling page (give it to CreateHIT's Question);
- `prolific-url --run N`: the study URL to give Prolific (its placeholders filled by Prolific);
- `configure --run N --prolific-completion-code CODE`: the run's own completion code;
- `payments --run N --format mturk|prolific`: the bonus CSV from the cost ledger (approved
  work only: labels rejected in the review are left out).
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
from decimal import Decimal, InvalidOperation
from pathlib import Path

from backend.cli._database import open_database

PAYMENT_FORMATS = ("mturk", "prolific")
DEFAULT_FRAME_HEIGHT = 900  # pixels: the page's roll-out, controls and submit button
# Prolific fills these in its study URL (its "URL parameters" option).
PROLIFIC_PLACEHOLDERS = (
    "PROLIFIC_PID={{%PROLIFIC_PID%}}&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}"
)
MTURK_CSV_HEADER = ("WorkerId", "AssignmentId", "BonusAmount", "Reason", "UniqueRequestToken")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "marketplace", help="run on MTurk or Prolific: the HIT's question, payments"
    )
    sub = parser.add_subparsers(dest="marketplace_command", required=True, metavar="ACTION")
    # Values are checked by the commands, not argparse: one line and exit status 2.
    question = sub.add_parser(
        "mturk-question", help="print the ExternalQuestion XML of the run's labelling page"
    )
    question.add_argument("--run", required=True, metavar="N", help="the run's id")
    question.add_argument(
        "--url", default=None, help="the server's public https address (default: LADDER_PUBLIC_URL)"
    )
    question.add_argument(
        "--frame-height",
        default=str(DEFAULT_FRAME_HEIGHT),
        metavar="PX",
        help=f"the HIT frame's height in pixels (default {DEFAULT_FRAME_HEIGHT}; 0: the window)",
    )
    question.set_defaults(func=cmd_mturk_question)

    study = sub.add_parser("prolific-url", help="print the study URL to give Prolific")
    study.add_argument("--run", required=True, metavar="N", help="the run's id")
    study.add_argument(
        "--url", default=None, help="the server's public https address (default: LADDER_PUBLIC_URL)"
    )
    study.set_defaults(func=cmd_prolific_url)

    configure = sub.add_parser("configure", help="a run's own marketplace settings")
    configure.add_argument("--run", required=True, metavar="N", help="the run's id")
    group = configure.add_mutually_exclusive_group(required=True)
    group.add_argument(
        "--prolific-completion-code",
        metavar="CODE",
        help="the code Prolific gave the study (else LADDER_PROLIFIC_COMPLETION_CODE)",
    )
    group.add_argument(
        "--clear-prolific-completion-code",
        action="store_true",
        help="use LADDER_PROLIFIC_COMPLETION_CODE again",
    )
    configure.set_defaults(func=cmd_configure)

    payments = sub.add_parser(
        "payments", help="write the bonus CSV of a run's marketplace work, from the ledger"
    )
    payments.add_argument("--run", required=True, metavar="N", help="the run's id")
    payments.add_argument("--format", required=True, help=" or ".join(PAYMENT_FORMATS))
    payments.add_argument(
        "--rate",
        default=None,
        metavar="MONEY",
        help="money per cost unit (default: LADDER_MARKETPLACE_PAY_RATE, else 1)",
    )
    payments.add_argument(
        "--approved-only",
        action="store_true",
        help="pay only labels an admin approved (default: every label not rejected)",
    )
    payments.add_argument(
        "--out", type=Path, default=None, help="the CSV file to write (default: standard output)"
    )
    payments.set_defaults(func=cmd_payments)


def _run_id(value: str) -> int:
    try:
        run_id = int(value)
    except ValueError:
        raise ValueError(f"--run must be a run id (a whole number), got {value!r}") from None
    if run_id < 1:
        raise ValueError(f"--run must be a run id (1 or more), got {value!r}")
    return run_id


def _check_run(run_id: int):
    """Settings, after checking the run exists and takes crowd labels (ValueError else)."""
    from backend.db.marketplaces import Refused, check_run

    settings, db = open_database()
    try:
        with db.session(write=False) as session:
            try:
                check_run(session, run_id)
            except Refused as exc:
                raise ValueError(str(exc)) from None
    finally:
        db.dispose()
    return settings


def _base_url(given: str | None, settings) -> str:
    base = (given or settings.public_url or "").rstrip("/")
    if not base:
        raise ValueError("give the server's public https address: --url or LADDER_PUBLIC_URL")
    return base


def cmd_mturk_question(args: argparse.Namespace) -> int:
    from backend.db.marketplaces import external_question_xml

    run_id = _run_id(args.run)
    try:
        height = int(args.frame_height)
    except ValueError:
        raise ValueError(f"--frame-height must be pixels, got {args.frame_height!r}") from None
    settings = _check_run(run_id)
    page = f"{_base_url(args.url, settings)}/label?run={run_id}"
    sys.stdout.write(external_question_xml(page, height))
    return 0


def cmd_prolific_url(args: argparse.Namespace) -> int:
    run_id = _run_id(args.run)
    settings = _check_run(run_id)
    base = _base_url(args.url, settings)
    if not base.startswith("https://"):
        raise ValueError(f"a study URL must be https, got {base!r}")
    print(f"{base}/label?run={run_id}&{PROLIFIC_PLACEHOLDERS}")
    return 0


def cmd_configure(args: argparse.Namespace) -> int:
    from backend.db.errors import NotFound
    from backend.db.marketplaces import set_completion_code

    run_id = _run_id(args.run)
    code = None if args.clear_prolific_completion_code else args.prolific_completion_code
    _, db = open_database()
    try:
        with db.session() as session:
            try:
                set_completion_code(session, run_id, code)
            except NotFound as exc:
                raise ValueError(str(exc)) from None
    finally:
        db.dispose()
    what = f"completion code {code}" if code else "the default completion code"
    print(f"run {run_id}: Prolific sends its participants back with {what}", file=sys.stderr)
    return 0


def payments_csv(rows, marketplace: str, rate: Decimal, run_id: int) -> tuple[str, Decimal, int]:
    """(CSV text, total money, rows) for `payment_rows`' answer: MTurk's bonus columns (one row
    per assignment, as `aws mturk send-bonus` takes them), or Prolific's bulk bonus lines
    (`participant id,amount`, one per participant, no header)."""
    from backend.db.marketplaces import money

    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    total = Decimal("0.00")
    written = 0
    if marketplace == "mturk":
        writer.writerow(MTURK_CSV_HEADER)
        for p in rows:
            amount = money(p.cost, rate)
            if amount <= 0:
                continue
            reason = f"Ladder run {run_id}: {p.labels} approved labels of one roll-out"
            writer.writerow(
                (p.worker_id, p.external_id, f"{amount:.2f}", reason, f"ladder-{p.assignment_id}")
            )
            total += amount
            written += 1
        return out.getvalue(), total, written
    by_participant: dict[str, float] = {}
    for p in rows:
        by_participant[p.worker_id] = by_participant.get(p.worker_id, 0.0) + p.cost
    for participant, cost in by_participant.items():
        amount = money(cost, rate)
        if amount <= 0:
            continue
        writer.writerow((participant, f"{amount:.2f}"))
        total += amount
        written += 1
    return out.getvalue(), total, written


def cmd_payments(args: argparse.Namespace) -> int:
    from backend.db.errors import NotFound
    from backend.db.marketplaces import payment_rows

    run_id = _run_id(args.run)
    if args.format not in PAYMENT_FORMATS:
        raise ValueError(
            f"--format must be one of {', '.join(PAYMENT_FORMATS)}, got {args.format!r}"
        )
    out: Path | None = args.out
    if out is not None and out.exists():
        raise ValueError(f"--out {out} exists already")
    if out is not None and not out.parent.is_dir():
        raise ValueError(f"--out {out}: the folder {out.parent} does not exist")
    settings, db = open_database()
    try:
        raw = args.rate if args.rate is not None else repr(settings.marketplace_pay_rate)
        try:
            rate = Decimal(raw)
        except InvalidOperation:
            raise ValueError(f"--rate must be money per cost unit, got {raw!r}") from None
        if not rate.is_finite() or rate < 0:
            raise ValueError(f"--rate must be money per cost unit (0 or more), got {raw!r}")
        with db.session(write=False) as session:
            try:
                rows = payment_rows(session, run_id, args.format, approved_only=args.approved_only)
            except NotFound as exc:
                raise ValueError(str(exc)) from None
    finally:
        db.dispose()
    text, total, written = payments_csv(rows, args.format, rate, run_id)
    if out is None:
        sys.stdout.write(text)
    else:
        with out.open("x", newline="") as f:
            f.write(text)
    what = "approved labels" if args.approved_only else "labels not rejected"
    print(
        f"run {run_id}, {args.format}: {written} payments, {total:.2f} in all "
        f"({what}, {rate} per cost unit){f', to {out}' if out else ''}",
        file=sys.stderr,
    )
    return 0
