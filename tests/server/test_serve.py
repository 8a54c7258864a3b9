"""`coilpilot serve` for real: uvicorn in its own process, the controller worker spawned by
the lifespan, the health endpoint over HTTP, and a clean shutdown that stops the worker."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from control.errors import InvalidInput
from server.settings import load_settings


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_serve_starts_the_worker_reports_health_and_stops_it(tmp_path: Path):
    port = _free_port()
    env = {
        **os.environ,
        "COILPILOT_WORKER_READY_TIMEOUT_S": "60",
        "COILPILOT_VISER_PORT": str(_free_port()),
    }
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "server.cli",
            "serve",
            "--port",
            str(port),
            "--data-dir",
            str(tmp_path),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    try:
        deadline = time.monotonic() + 90.0
        body = None
        while time.monotonic() < deadline:
            try:
                response = httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=2.0)
                body = response.json()
                if body["status"] == "ok":
                    break
            except httpx.HTTPError:
                pass
            assert process.poll() is None, process.stdout.read() if process.stdout else ""
            time.sleep(0.2)
        assert body is not None and body["status"] == "ok", body
        assert body["worker"]["alive"] and body["robot"] == "twin"
        assert body["session"]["state"] == "idle"
        worker_pid = body["worker"]["pid"]
        assert tmp_path.is_dir()
        process.send_signal(signal.SIGINT)
        process.wait(30)
        output = process.stdout.read() if process.stdout else ""
        assert process.returncode == 0, output
        assert "controller worker stopped" in output
        with pytest.raises(ProcessLookupError):
            os.kill(worker_pid, 0)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(10)
        if process.stdout is not None:
            process.stdout.close()


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"robot": "ur"}, "COILPILOT_ROBOT"),
        ({"tracker": "polaris"}, "COILPILOT_TRACKER"),
        ({"port": 0}, "COILPILOT_PORT"),
        ({"database_url": "mysql://x"}, "COILPILOT_DATABASE_URL"),
    ],
)
def test_bad_settings_name_the_variable(overrides, match):
    with pytest.raises(InvalidInput, match=match):
        load_settings(**overrides)


def test_serve_with_a_bad_option_fails_with_a_message(capsys):
    from server import cli

    assert cli.main(["serve", "--robot", "ur"]) == 1
    assert "COILPILOT_ROBOT" in capsys.readouterr().err
