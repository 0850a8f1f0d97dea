"""`ladder marketplace` as an operator runs it (SQLite and PostgreSQL): the
ExternalQuestion against the schema's shape, the completion code, and the payment files from the
ledger with rejected labels left out. The work paid is done through HTTP, as a marketplace's
worker does it (test_marketplaces.py's links)."""

from __future__ import annotations

import csv
import io
import os
import subprocess
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from decimal import Decimal
from urllib.parse import urlsplit

import pytest
from api_support import PASSWORD, REPO
from sqlalchemy import select
from test_marketplaces import PID, STUDY, label_all, mturk_link, open_page, prolific_link

from backend.cli import main
from backend.db.marketplaces import EXTERNAL_QUESTION_NS, money, set_completion_code
from backend.db.models import Label
from backend.db.people import create_person
from backend.db.reviews import review_label
from backend.settings import get_settings

LADDER = str(REPO / ".venv/bin/ladder")
NS = f"{{{EXTERNAL_QUESTION_NS}}}"


@dataclass
class Result:
    returncode: int
    stdout: str
    stderr: str


@pytest.fixture
def ladder(monkeypatch, capsys):
    """`ladder marketplace ARGS` against the test's database: in this process (the commands
    read their settings from the environment, as in a shell; a subprocess costs seconds)."""

    def run(world, *args: str, **env: str) -> Result:
        for name in [k for k in os.environ if k.startswith("LADDER_")]:
            monkeypatch.delenv(name)
        monkeypatch.setenv("LADDER_DATA_DIR", str(world.settings.data_dir))
        monkeypatch.setenv("DATABASE_URL", world.settings.sqlalchemy_url)
        for name, value in env.items():
            monkeypatch.setenv(name, value)
        get_settings.cache_clear()
        capsys.readouterr()
        try:
            code = main(["marketplace", *args])
        finally:
            get_settings.cache_clear()
        out = capsys.readouterr()
        return Result(code, out.out, out.err)

    return run


def refused(r: subprocess.CompletedProcess, words: str) -> None:
    assert r.returncode == 2, r.stdout + r.stderr
    assert words in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_the_external_question_has_the_schemas_shape(world, ladder):
    run_id = world.run()
    # As an operator runs it, once: a subprocess.
    environment = {k: v for k, v in os.environ.items() if not k.startswith("LADDER_")}
    environment.update(
        LADDER_DATA_DIR=str(world.settings.data_dir), DATABASE_URL=world.settings.sqlalchemy_url
    )
    r = subprocess.run(
        [LADDER, "marketplace", "mturk-question", "--run", str(run_id)]
        + ["--url", "https://ladder.example.org/"],
        env=environment,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    root = ET.fromstring(r.stdout.encode())
    # ExternalQuestion.xsd (2006-07-14): a sequence of ExternalURL (xs:anyURI) and FrameHeight
    # (xs:integer), nothing else, in the schema's namespace.
    assert root.tag == f"{NS}ExternalQuestion"
    assert [child.tag for child in root] == [f"{NS}ExternalURL", f"{NS}FrameHeight"]
    url, height = root[0].text, root[1].text
    assert url == f"https://ladder.example.org/label?run={run_id}"
    assert urlsplit(url).scheme == "https" and int(height) == 900
    assert all(not child.attrib and len(child) == 0 for child in root)
    # The address from the setting, a frame height of the whole window.
    r = ladder(
        world,
        "mturk-question",
        "--run",
        str(run_id),
        "--frame-height",
        "0",
        LADDER_PUBLIC_URL="https://crowd.example.org",
    )
    root = ET.fromstring(r.stdout.encode())
    assert root[0].text.startswith("https://crowd.example.org/label?") and root[1].text == "0"
    refused(ladder(world, "mturk-question", "--run", str(run_id)), "--url or LADDER_PUBLIC_URL")
    refused(
        ladder(world, "mturk-question", "--run", str(run_id), "--url", "http://plain.example"),
        "only https",
    )
    refused(
        ladder(world, "mturk-question", "--run", "99999", "--url", "https://a.example"),
        "no run 99999",
    )
    no_crowd = world.run(tiers=[{"tier": "analytical", "demos": 3}])
    refused(
        ladder(world, "mturk-question", "--run", str(no_crowd), "--url", "https://a.example"),
        "takes no crowd labels",
    )
    refused(
        ladder(world, "mturk-question", "--run", str(run_id), "--frame-height", "tall"),
        "--frame-height must be pixels",
    )


def test_the_prolific_url_and_completion_code(world, ladder):
    run_id = world.run()
    r = ladder(world, "prolific-url", "--run", str(run_id), "--url", "https://ladder.example.org")
    assert r.stdout.strip() == (
        f"https://ladder.example.org/label?run={run_id}&PROLIFIC_PID={{{{%PROLIFIC_PID%}}}}"
        "&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}"
    )
    refused(
        ladder(world, "configure", "--run", str(run_id), "--prolific-completion-code", "no way!"),
        "completion code",
    )
    r = ladder(world, "configure", "--run", str(run_id), "--prolific-completion-code", "C0DE99")
    assert r.returncode == 0, r.stderr
    assert world.client.get(prolific_link(run_id)).status_code == 200  # the page takes it now


def test_payment_files_pay_approved_work_from_the_ledger(world, ladder):
    run_id = world.run()
    for seed in range(3):
        world.rollout(run_id, "crowd", n=5, seed=seed)
    with world.db.session() as s:
        set_completion_code(s, run_id, "PAYCODE")
    client = world.client
    sessions = {}
    for worker, assignment in (("A1FIRSTWORKER", "3ASSIGNONE"), ("A2SECONDWORKER", "3ASSIGNTWO")):
        client.cookies.clear()
        sessions[worker] = label_all(
            client, *open_page(client, mturk_link(run_id, workerId=worker, assignmentId=assignment))
        )
    client.cookies.clear()
    sessions[PID] = label_all(client, *open_page(client, prolific_link(run_id)))
    # An MTurk worker who opened the HIT but labelled nothing is paid nothing.
    client.cookies.clear()
    open_page(client, mturk_link(run_id, workerId="A3IDLE", assignmentId="3ASSIGNIDLE"))

    with world.db.session() as s:
        admin_id = create_person(s, "reviewer", PASSWORD, "admin", world.settings).id
        first = s.scalars(
            select(Label.id)
            .where(Label.assignment_id == sessions["A1FIRSTWORKER"]["assignment_id"])
            .order_by(Label.id)
        ).all()
        second = s.scalars(
            select(Label.id).where(
                Label.assignment_id == sessions["A2SECONDWORKER"]["assignment_id"]
            )
        ).all()
        for label_id in first[:2]:
            review_label(s, label_id, "rejected", admin_id)
        review_label(s, second[0], "approved", admin_id)

    # Crowd labels cost 0.1 per 100-frame demonstration: 0.001 each; at 100 per cost unit, 0.10.
    r = ladder(world, "payments", "--run", str(run_id), "--format", "mturk", "--rate", "100")
    assert r.returncode == 0, r.stderr
    rows = list(csv.reader(io.StringIO(r.stdout)))
    assert rows[0] == ["WorkerId", "AssignmentId", "BonusAmount", "Reason", "UniqueRequestToken"]
    paid = {row[0]: row for row in rows[1:]}
    assert set(paid) == {"A1FIRSTWORKER", "A2SECONDWORKER"}  # not the idle one, not Prolific's
    assert paid["A1FIRSTWORKER"][1:3] == ["3ASSIGNONE", "0.30"]  # 5 labels, 2 rejected
    assert paid["A2SECONDWORKER"][1:3] == ["3ASSIGNTWO", "0.50"]
    assert "3 approved labels" in paid["A1FIRSTWORKER"][3]
    token = f"ladder-{sessions['A1FIRSTWORKER']['assignment_id']}"
    assert paid["A1FIRSTWORKER"][4] == token
    assert "2 payments, 0.80 in all" in r.stderr

    approved = ladder(
        world, "payments", "--run", str(run_id), "--format", "mturk", "--rate", "100",
        "--approved-only",
    )  # fmt: skip
    rows = list(csv.reader(io.StringIO(approved.stdout)))[1:]
    assert [(row[0], row[2]) for row in rows] == [("A2SECONDWORKER", "0.10")]

    out = world.settings.data_dir / "prolific.csv"
    r = ladder(
        world, "payments", "--run", str(run_id), "--format", "prolific", "--out", str(out),
        LADDER_MARKETPLACE_PAY_RATE="100",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert out.read_text() == f"{PID},0.50\n"  # Prolific's bulk bonus lines: id,amount
    assert STUDY not in out.read_text()

    refused(
        ladder(world, "payments", "--run", str(run_id), "--format", "prolific", "--out", str(out)),
        "exists already",
    )
    refused(ladder(world, "payments", "--run", str(run_id), "--format", "upwork"), "--format")
    refused(
        ladder(world, "payments", "--run", str(run_id), "--format", "mturk", "--rate", "-1"),
        "--rate",
    )
    refused(ladder(world, "payments", "--run", "424242", "--format", "mturk"), "no run 424242")


def test_a_bonus_is_rounded_to_the_cent_half_up():
    assert money(0.005, Decimal("1")) == Decimal("0.01")
    assert money(0.0049, Decimal("1")) == Decimal("0.00")
    assert money(0.005 - 0.002, Decimal("100")) == Decimal("0.30")  # float noise is not money
