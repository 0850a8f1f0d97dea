"""`ladder worker` started while PostgreSQL is unreachable (restarting, or not up yet) waits for
it, up to LADDER_WORKER_DATABASE_WAIT_SECONDS, then works; past that it exits with the error."""

from __future__ import annotations

import contextlib
import socket
import socketserver
import threading
import time
from pathlib import Path

import pytest
from sqlalchemy.engine import make_url
from test_signals import start_worker  # the same worker process as the signal tests

from backend.health import free_port

pytestmark = [
    pytest.mark.slow,
    pytest.mark.postgres,
    pytest.mark.parametrize("backend", ["postgres"], indirect=True),
]


class _Forward(socketserver.BaseRequestHandler):
    """One client connection piped both ways to the real server."""

    target: tuple[str, int]

    def handle(self) -> None:
        upstream = socket.create_connection(self.target)

        def pipe(a: socket.socket, b: socket.socket) -> None:
            # Either side closing ends the pipe (an empty read, or an error): close the other.
            with contextlib.suppress(OSError):
                while data := a.recv(65536):
                    b.sendall(data)
            b.close()

        back = threading.Thread(target=pipe, args=(upstream, self.request), daemon=True)
        back.start()
        pipe(self.request, upstream)
        back.join(5)


def _url_via(url: str, port: int) -> str:
    return make_url(url).set(host="127.0.0.1", port=port).render_as_string(hide_password=False)


def test_a_worker_started_before_the_database_is_reachable_waits_for_it(settings, tmp_path):
    real = make_url(settings.sqlalchemy_url)
    port = free_port()
    proxied = settings.model_copy(update={"database_url": _url_via(settings.sqlalchemy_url, port)})
    worker = start_worker(proxied, tmp_path, LADDER_WORKER_DATABASE_WAIT_SECONDS="60")
    server = None
    try:
        log = tmp_path / "worker.log"
        deadline = time.monotonic() + 60
        while "database unreachable" not in log.read_text(errors="replace"):
            assert worker.poll() is None, log.read_text()
            assert time.monotonic() < deadline, "the worker never said it was waiting"
            time.sleep(0.2)
        # Now the database appears at the address the worker was given.
        handler = type(
            "Forward", (_Forward,), {"target": (real.host or "127.0.0.1", real.port or 5432)}
        )
        server = socketserver.ThreadingTCPServer(("127.0.0.1", port), handler)
        server.daemon_threads = True
        threading.Thread(target=server.serve_forever, daemon=True).start()
        deadline = time.monotonic() + 60
        while " worker " not in log.read_text(errors="replace") or "lease" not in log.read_text():
            assert worker.poll() is None, log.read_text()
            assert time.monotonic() < deadline, log.read_text()
            time.sleep(0.2)
    finally:
        worker.terminate()
        worker.wait(timeout=60)
        if server is not None:
            server.shutdown()
            server.server_close()


def test_past_its_wait_a_worker_gives_up_with_the_error(settings, tmp_path: Path):
    proxied = settings.model_copy(
        update={"database_url": _url_via(settings.sqlalchemy_url, free_port())}
    )
    started = time.monotonic()
    worker = start_worker(proxied, tmp_path, LADDER_WORKER_DATABASE_WAIT_SECONDS="2")
    assert worker.wait(timeout=60) != 0
    assert time.monotonic() - started >= 2
    text = (tmp_path / "worker.log").read_text(errors="replace")
    assert "database unreachable" in text and "Connection refused" in text
