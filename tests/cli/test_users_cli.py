"""`ladder users create` where no database is: it creates none, and says where it looked and
which setting picks the folder (a `ladder migrate` there would set up a second, empty database)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

LADDER = str(Path(__file__).resolve().parents[2] / ".venv/bin/ladder")


def test_users_create_without_a_database_creates_none_and_names_the_folder(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DATABASE_URL", "LADDER_DATA_DIR")}
    args = ["users", "create", "--username", "ada", "--password", "long enough", "--role", "crowd"]
    r = subprocess.run(
        [LADDER, *args], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 2
    assert f"no Ladder database at {tmp_path / 'data' / 'ladder.db'}" in r.stderr
    assert "LADDER_DATA_DIR is not set" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr  # one line, no traceback
    assert not (tmp_path / "data" / "ladder.db").exists()
    # Named explicitly, the same.
    env["LADDER_DATA_DIR"] = str(tmp_path / "elsewhere")
    r = subprocess.run(
        [LADDER, *args], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 2 and "LADDER_DATA_DIR names" in r.stderr
    assert not (tmp_path / "elsewhere" / "ladder.db").exists()
