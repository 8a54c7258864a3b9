"""`coilpilot serve` for real: uvicorn in its own process, the UR emulator and the controller
worker started by the lifespan (robot ur-emulator: ur_rtde against the emulated UR), the health
endpoint over HTTP, and a clean shutdown that stops the worker, then the emulator."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from support.net import free_port

from control.errors import InvalidInput
from control.realtime import kernel_preemption
from server.backends import parse_robot, resolve_robot
from server.settings import load_settings


def serve(tmp_path: Path, *options: str) -> tuple[dict[str, Any], str]:
    """Run ``coilpilot serve`` with ``options`` until its health is ok, stop it with SIGINT
    (asserting a clean exit and that its worker is gone); the health answer and the output."""
    port = free_port()
    env = {
        **os.environ,
        "COILPILOT_WORKER_READY_TIMEOUT_S": "60",
        "COILPILOT_VISER_PORT": str(free_port()),
    }
    command = [sys.executable, "-m", "server.cli", "serve", "--port", str(port)]
    process = subprocess.Popen(
        [*command, "--data-dir", str(tmp_path), *options],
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
        assert body["worker"]["alive"] and body["session"]["state"] == "idle"
        # the worker read this machine's kernel preemption model and reports it
        assert body["worker"]["kernel_preemption"] == kernel_preemption().model
        worker_pid = body["worker"]["pid"]
        assert tmp_path.is_dir()
        process.send_signal(signal.SIGINT)
        process.wait(30)
        output = process.stdout.read() if process.stdout else ""
        assert process.returncode == 0, output
        assert "controller worker stopped" in output
        with pytest.raises(ProcessLookupError):
            os.kill(worker_pid, 0)
        return body, output
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(10)
        if process.stdout is not None:
            process.stdout.close()


def test_serve_starts_the_emulator_and_the_worker_reports_health_and_stops_both(tmp_path: Path):
    body, output = serve(tmp_path, "--robot", "ur-emulator")
    assert body["robot"] == "ur-emulator"
    assert "robot ur-emulator (configured)" in output
    assert "worker ready: robot URRobot, tracker EmulatorStylusGuide" in output
    assert "UR emulator stopped (exit code 0)" in output
    assert output.index("controller worker stopped") < output.index("UR emulator stopped")


def test_serve_by_default_takes_the_ur_rtde_path_where_the_kernel_can_hold_the_loop(
    tmp_path: Path,
):
    chosen, why = resolve_robot(parse_robot("auto"))
    body, output = serve(tmp_path)
    assert body["robot"] == chosen.text and why in output
    if chosen.kind == "ur-emulator":
        assert "worker ready: robot URRobot" in output
    else:  # this VM (docs/ur-emulator.md): the direct twin, and the log says why
        assert "worker ready: robot TwinRobot" in output and "UR emulator" not in output
        assert "cannot hold the 2 ms loop" in why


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


def test_first_start_makes_an_admin_who_can_log_in_and_everything_else_needs_a_token(
    tmp_path: Path, monkeypatch
):
    from fastapi.testclient import TestClient

    from server.app import create_app

    monkeypatch.setenv("COILPILOT_ADMIN_PASSWORD", "a long enough secret")
    settings = load_settings(robot="twin", data_dir=tmp_path, viser_port=free_port())
    with TestClient(create_app(settings)) as client:
        assert (tmp_path / "coilpilot.db").is_file()
        assert client.get("/api/v1/health").status_code == 200
        unauthorized = client.get("/api/v1/auth/me")
        assert unauthorized.status_code == 401 and "Bearer" in unauthorized.json()["detail"]
        wrong = client.post("/api/v1/auth/login", json={"name": "admin", "password": "nope"})
        assert wrong.status_code == 401 and wrong.json()["detail"] == "wrong user name or password"
        ok = client.post(
            "/api/v1/auth/login", json={"name": "admin", "password": "a long enough secret"}
        )
        assert ok.status_code == 200
        token = ok.json()["token"]
        me = client.get("/api/v1/auth/me", headers={"Authorization": f"Bearer {token}"})
        assert me.json() == {"id": 1, "name": "admin", "role": "admin"}
        bad = client.get("/api/v1/auth/me", headers={"Authorization": "Bearer cp_forged"})
        assert bad.status_code == 401
        missing = client.post("/api/v1/auth/login", json={"name": "admin"})
        assert missing.status_code == 422
        assert missing.json()["problems"][0]["field"] == "body.password"


def test_user_add_reads_the_password_from_stdin_and_refuses_weak_ones(tmp_path: Path):
    def add(name: str, role: str, password: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "server.cli", "user", "add", name, "--role", role,
             "--data-dir", str(tmp_path)],
            check=False, input=password + "\n", capture_output=True, text=True, timeout=60,
        )  # fmt: skip

    done = add("operator1", "operator", "twelve chars long")
    assert done.returncode == 0, done.stderr
    assert "operator1" in done.stdout and "twelve" not in done.stdout + done.stderr
    weak = add("operator2", "operator", "short")
    assert weak.returncode == 1 and "at least 12 characters" in weak.stderr
    again = add("operator1", "reviewer", "another long password")
    assert again.returncode == 1 and "exists already" in again.stderr


def test_the_live_websocket_needs_a_token_and_then_streams(tmp_path: Path, monkeypatch):
    from fastapi.testclient import TestClient
    from starlette.websockets import WebSocketDisconnect

    from server.app import create_app

    monkeypatch.setenv("COILPILOT_ADMIN_PASSWORD", "a long enough secret")
    settings = load_settings(robot="twin", data_dir=tmp_path, viser_port=free_port())
    with TestClient(create_app(settings)) as client:
        with pytest.raises(WebSocketDisconnect) as refused, client.websocket_connect("/ws/live"):
            pass
        assert refused.value.code == 1008
        token = client.post(
            "/api/v1/auth/login", json={"name": "admin", "password": "a long enough secret"}
        ).json()["token"]
        with client.websocket_connect(f"/ws/live?token={token}") as ws:
            kinds = set()
            for _ in range(20):
                message = ws.receive_json()
                kinds.add(message["kind"])
                if message["kind"] == "telemetry":
                    assert message["session_state"] == "idle"
                    assert isinstance(message["seq"], int)
            assert "telemetry" in kinds


def test_a_session_left_running_by_a_dead_server_is_marked_interrupted_on_start(
    tmp_path: Path,
):
    """What a crash leaves: a session started and never ended. (The end-to-end crash test,
    killing a server mid-session, comes with the session API.)"""
    from fastapi.testclient import TestClient
    from sqlmodel import Session, select
    from support.db import subject_database

    from server.app import create_app
    from server.db.events import verify_chain
    from server.db.models import EventLog, TreatmentSession, utc_now

    engine, user_id, subject_id = subject_database(tmp_path / "coilpilot.db", code="S1")
    with Session(engine) as db:
        running = TreatmentSession(
            subject_id=subject_id, operator_id=user_id, state="in_contact", started_at=utc_now()
        )
        ended = TreatmentSession(
            subject_id=subject_id, operator_id=user_id, state="done", started_at=utc_now(),
            ended_at=utc_now(), outcome="done",
        )  # fmt: skip
        db.add(running)
        db.add(ended)
        db.commit()
        running_id, ended_id = running.id, ended.id
    settings = load_settings(
        robot="twin",
        data_dir=tmp_path,
        viser_port=free_port(),
        admin_password="a long enough secret",
    )
    with TestClient(create_app(settings)):
        pass
    with Session(engine) as db:
        assert db.get(TreatmentSession, running_id).interrupted
        assert db.get(TreatmentSession, running_id).outcome == "interrupted"
        assert not db.get(TreatmentSession, ended_id).interrupted
        events = db.exec(select(EventLog).where(EventLog.kind == "session.interrupted")).all()
        assert [e.treatment_id for e in events] == [running_id]
        assert verify_chain(db).ok
    engine.dispose()
