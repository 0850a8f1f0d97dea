"""Fixtures for the pages' tests in real Chromium: a real server, real data, a real browser.

- `server`: uvicorn running the app on a free port (browser_helpers.running_server), with a
  temporary LADDER_DATA_DIR and its SQLite database migrated to head; the same database is opened
  here so tests set up runs and roll-outs through the service layer (as the worker would) and
  read results back.
- `browser`: Debian's Chromium driven by Playwright; `page` is a fresh context at 1280x800.
- `data`: a helper that makes people, runs and roll-outs of real simulated frames
  (browser_helpers.Data).

Screenshots go to artifacts/screenshots/ (gitignored).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from browser_helpers import Data, Server, running_server

CHROMIUM = Path("/usr/bin/chromium")
VIEWPORT = {"width": 1280, "height": 800}


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    data_dir = tmp_path_factory.mktemp("ladder-data")
    with running_server(data_dir, "browser-tests-secret-key-of-sufficient-length") as server:
        # The known-answer frames, built once here (the simulated expert plans each one), so no
        # test waits for the tutorial to build them on first use.
        Data(server).known_answers()
        yield server


@pytest.fixture(scope="session")
def browser():
    if not CHROMIUM.exists():
        pytest.skip("Debian's chromium is not installed (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(
            executable_path=str(CHROMIUM),
            headless=True,
            args=[
                "--no-sandbox",
                "--disable-gpu",
                "--disable-background-networking",
                "--disable-component-update",
            ],
        )
        yield b
        b.close()


@pytest.fixture
def context(browser):
    ctx = browser.new_context(viewport=VIEWPORT)
    # Generous: the machine running the suite may be busy with other work.
    ctx.set_default_timeout(30_000)
    yield ctx
    ctx.close()


@pytest.fixture
def page(context):
    p = context.new_page()
    errors: list[str] = []
    p.on("pageerror", lambda exc: errors.append(str(exc)))
    p.on("dialog", lambda d: errors.append(f"dialog opened: {d.message}") or d.dismiss())
    p.js_errors = errors
    yield p
    assert not errors, f"JavaScript errors or dialogs on the page: {errors}"


@pytest.fixture
def data(server) -> Data:
    return Data(server)
