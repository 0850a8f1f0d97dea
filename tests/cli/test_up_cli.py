"""`ladder up --help` explains every option, and --data-dir picks the data folder for everything
`ladder up` starts (issue 13, bug 9)."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import pytest

from backend.cli import build_parser
from backend.cli import up as up_cli
from backend.settings import get_settings

REPO = Path(__file__).resolve().parents[2]


def _up_parser() -> argparse.ArgumentParser:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices["up"]


def test_every_option_of_up_has_help():
    undocumented = [
        action.option_strings
        for action in _up_parser()._actions
        if action.option_strings and not (action.help and action.help.strip())
    ]
    assert undocumented == []
    r = subprocess.run(
        [sys.executable, "-m", "backend", "up", "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    text = " ".join(r.stdout.split())  # argparse wraps lines
    for words in (
        "--host HOST address the server listens on (default 127.0.0.1",
        "--port PORT port the server listens on (default 8000)",
        "--data-dir PATH the data folder",
        "(default LADDER_DATA_DIR, else ./data)",
        "--bot-pace {human,fast} with --bots: human",
    ):
        assert words in text, r.stdout


def test_data_dir_is_the_folder_the_database_and_every_started_process_use(tmp_path, monkeypatch):
    monkeypatch.setenv("LADDER_DATA_DIR", str(tmp_path / "not-this-one"))
    monkeypatch.delenv("DATABASE_URL", raising=False)
    monkeypatch.delenv("LADDER_DATABASE_URL", raising=False)
    seen: dict[str, object] = {}

    class Stop(Exception):
        pass

    def prepare(**_kwargs):
        # Where `ladder up` would migrate and seed, and what its children would inherit.
        seen["settings"] = get_settings().data_dir
        seen["url"] = get_settings().sqlalchemy_url
        seen["env"] = os.environ["LADDER_DATA_DIR"]
        raise Stop

    monkeypatch.setattr(up_cli, "prepare", prepare)
    monkeypatch.setattr(up_cli, "_port_free", lambda host, port: True)
    get_settings.cache_clear()
    chosen = tmp_path / "chosen"
    args = build_parser().parse_args(["up", "--data-dir", str(chosen), "--port", "8123"])
    try:
        with pytest.raises(Stop):
            args.func(args)
    finally:
        get_settings.cache_clear()  # the next test reads its own environment
    assert Path(seen["settings"]).resolve() == chosen.resolve()
    assert seen["env"] == str(chosen.resolve())
    assert str(chosen / "ladder.db") in str(seen["url"])
