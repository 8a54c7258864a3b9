"""The FastAPI application: its lifespan starts the controller worker and stops it.

:func:`create_app` builds the app from one :class:`~server.settings.Settings`. The lifespan
creates the data directory, starts the worker (``control.link.WorkerLink`` with the backends
the settings name) and, on shutdown, stops it (the robot made safe by the worker). Routes are
thin and reach the robot only through the link (``app.state.link``).

On start the lifespan migrates the database, waits for a worker a dead server left running
(it must not drive the robot next to the new one), marks the sessions that server left
running as interrupted, stores the telemetry its orphaned worker left (server.tail_recovery),
and creates the first administrator if there is no user. It then starts the
live broadcaster (server.live) and the 3D view (server.scene, viser on 127.0.0.1, moved at
30 Hz), and on shutdown stops everything in reverse order.

Routes: ``GET /api/v1/health`` (no authentication), ``POST /api/v1/auth/login``,
``GET /api/v1/auth/me``, ``/ws/live`` (token), the admin routes (server.api.admin), subjects
(server.api.subjects), calibrations (server.api.calibrations), registrations and targets
(server.api.navigation), sessions, the control lock and robot/tracker status
(server.api.sessions, over server.treatments), and the authenticated 3D view at ``/view/``
(server.viewproxy). Typed errors map to HTTP: NotFound 404, InvalidInput 400, a state conflict,
a held lock or a refused command 409, a busy or lost worker 503.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy import Engine
from sqlalchemy.exc import OperationalError
from sqlmodel import Session, col, select

from control.errors import CoilPilotError, InvalidInput
from control.link import CommandRefused, LinkConfig, WorkerBusy, WorkerLink, WorkerUnavailable
from control.session import IllegalTransition
from server import backends, installation, tail_recovery
from server.api import admin, calibrations, navigation, review, sessions, subjects
from server.api.auth import include_auth_routes
from server.auth import ensure_admin, principal_for
from server.calibration_runs import CalibrationRuns
from server.control_lock import ControlLock, LockRequired
from server.db.engine import make_engine, migrate
from server.db.events import append_event
from server.db.models import TreatmentSession
from server.live import LiveBroadcaster
from server.recorder import Recorder
from server.review import ExportTickets
from server.scene import Scene3D
from server.settings import Settings
from server.treatments import Conflict, NotFound, TreatmentRunner
from server.viewproxy import mount_view_proxy
from sim.ur_emulator.process import EmulatorProcess

_log = logging.getLogger("uvicorn.error")  # the server's lifecycle lines go with uvicorn's

API = "/api/v1"


def _backend_spec(settings: Settings) -> tuple[backends.BackendSpec, str]:
    """The worker's backends, with ``--robot auto`` resolved for this machine, and why."""
    robot, why = backends.resolve_robot(backends.parse_robot(settings.robot))
    spec = backends.BackendSpec(robot=robot, tracker=backends.parse_tracker(settings.tracker))
    return spec, why


def _start_emulator(spec: backends.BackendSpec) -> EmulatorProcess | None:
    """Start the UR emulator process the worker will drive (robot ``ur-emulator``), or None."""
    config = backends.emulator_config(spec)
    if config is None:
        return None
    emulator = EmulatorProcess(config)
    emulator.start()
    _log.info(
        "UR emulator on %s (dashboard %d, RTDE %d, OpenIGTLink %d; the twin inside, pid %s)",
        emulator.host,
        emulator.dashboard_port,
        emulator.rtde_port,
        emulator.igtl_port,
        emulator.pid,
    )
    return emulator


def _installation(settings: Settings, spec: backends.BackendSpec) -> installation.Installation:
    """The site's geometry: the twin's own, or the file ``COILPILOT_INSTALLATION_FILE``."""
    if settings.installation_file is not None:
        return installation.from_file(settings.installation_file)
    if spec.robot.kind in ("twin", "ur-emulator"):
        return installation.for_twin(spec.twin)
    raise InvalidInput(
        "COILPILOT_INSTALLATION_FILE must name the site's installation file (coil, marker "
        "and stylus geometry, docs/installation.md) when the robot is a real UR"
    )


def _status_of(exc: CoilPilotError) -> int:
    """The HTTP status of a typed error (module docstring of server.api.sessions)."""
    if isinstance(exc, NotFound):
        return 404
    if isinstance(exc, WorkerBusy | WorkerUnavailable):
        return 503
    if isinstance(exc, Conflict | LockRequired | CommandRefused | IllegalTransition):
        return 409
    if isinstance(exc, InvalidInput):
        return 400
    return 409


SCENE_RATE_HZ = 30.0
"""The 3D view moves at most this often (viser coalesces at 60 Hz anyway)."""


async def _move_scene(link: WorkerLink, scene: Scene3D) -> None:
    last = -1
    while True:
        row = link.latest_telemetry()
        if row is not None and int(row["seq"][0]) != last:
            last = int(row["seq"][0])
            try:
                scene.update(row[0])
            except Exception:  # the view must never take the server down
                _log.exception("3D view update failed")
        await asyncio.sleep(1.0 / SCENE_RATE_HZ)


def mark_interrupted(engine: Engine) -> list[int]:
    """Mark every treatment session that started and never ended as interrupted (the server
    stopped or crashed under it), with an event each; returns their ids."""
    with Session(engine) as db:
        running = db.exec(
            select(TreatmentSession).where(
                col(TreatmentSession.started_at).is_not(None),
                col(TreatmentSession.ended_at).is_(None),
                col(TreatmentSession.interrupted).is_(False),
            )
        ).all()
        ids = []
        for treatment in running:
            treatment.interrupted = True
            treatment.outcome = treatment.outcome or "interrupted"
            db.add(treatment)
            append_event(
                db,
                kind="session.interrupted",
                payload={"state": treatment.state, "last_seq": treatment.last_seq},
                treatment_id=treatment.id,
            )
            if treatment.id is not None:
                ids.append(treatment.id)
        db.commit()
        return ids


def create_app(settings: Settings) -> FastAPI:
    """The console's FastAPI app for ``settings`` (module docstring)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        settings.resolved_data_dir.mkdir(parents=True, exist_ok=True)
        url = settings.resolved_database_url
        migrate(url)
        engine = make_engine(url)
        app.state.engine = engine
        given = settings.admin_password.get_secret_value() if settings.admin_password else None
        tail_dir = settings.resolved_data_dir / tail_recovery.TAIL_DIR_NAME
        tail_recovery.wait_for_orphans(tail_dir)  # never two workers on one robot
        interrupted = mark_interrupted(engine)
        if interrupted:
            _log.warning(
                "treatment sessions %s were running when the server last stopped: marked "
                "interrupted (their telemetry up to the stop is kept)",
                ", ".join(str(i) for i in interrupted),
            )
        tail_recovery.recover_tails(engine, tail_dir)
        generated = ensure_admin(engine, given)
        if generated is not None:
            _log.warning(
                "first start: created user 'admin' with password %s (shown once: log in at "
                "POST %s/auth/login and change it)",
                generated,
                API,
            )
        spec, why = _backend_spec(settings)
        _log.info("%s", why)
        app.state.robot = spec.robot.text
        app.state.installation = _installation(settings, spec)
        emulator = _start_emulator(spec)
        try:
            link = WorkerLink(
                backends.factory(spec),
                LinkConfig(ready_timeout_s=settings.worker_ready_timeout_s, tail_dir=tail_dir),
                on_worker_died=backends.worker_death_guard(spec),
            )
            ready = link.start()
            _log.info("%s", ready.message)
            app.state.kernel_preemption = ready.data.get("kernel_preemption")
            app.state.link = link
            app.state.started_monotonic = time.monotonic()
            recorder = Recorder(engine, link)
            recorder.start()
            app.state.recorder = recorder
            lock = ControlLock()
            app.state.control_lock = lock
            scene = Scene3D(settings.viser_port)
            app.state.scene = scene
            treatments = TreatmentRunner(
                engine, link, recorder, lock, app.state.installation, scene=scene
            )
            treatments.start()
            app.state.treatments = treatments
            runs = CalibrationRuns(engine, link, app.state.installation)
            runs.start_following()
            app.state.calibration_runs = runs
            live = LiveBroadcaster(link, settings.live_rate_hz)
            live.start()
            app.state.live = live
            _log.info("3D view on http://127.0.0.1:%d (loopback only)", scene.port)
            scene_task = asyncio.get_running_loop().create_task(_move_scene(link, scene))
            try:
                yield
            finally:
                # Reverse order of start: the view, the stream, then the worker (robot made safe).
                scene_task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await scene_task
                scene.close()
                await live.stop()
                runs.stop_following()
                treatments.stop()
                code = link.stop()
                treatments.stop()  # the worker's last events (EXIT) into the log
                recorder.stop()
                link.close()
                _log.info("controller worker stopped (exit code %s)", code)
        finally:
            if emulator is not None:
                _log.info("UR emulator stopped (exit code %s)", emulator.stop())
            engine.dispose()

    app = FastAPI(
        title="CoilPilot",
        version="0.1",
        summary="Operator console for robotized TMS",
        lifespan=lifespan,
    )
    app.state.settings = settings
    mount_view_proxy(
        app,
        upstream_port_getter=lambda: app.state.scene.port,
        engine_getter=lambda: app.state.engine,
    )
    for router in (
        admin.router,
        subjects.router,
        calibrations.router,
        navigation.router,
        sessions.router,
        review.router,
    ):
        app.include_router(router)
    include_auth_routes(app)
    app.state.export_tickets = ExportTickets()

    @app.exception_handler(CoilPilotError)
    async def _coilpilot_error(request: Request, exc: CoilPilotError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=_status_of(exc))

    @app.exception_handler(OperationalError)
    async def _database_error(request: Request, exc: OperationalError) -> JSONResponse:
        _log.error("%s %s: the database refused: %s", request.method, request.url.path, exc.orig)
        detail = (
            f"the console's database refused this request ({exc.orig}): what it was to store "
            "is not stored (a command already sent to the robot stays sent: the live state "
            "shows it); try again once the database can be written (a full disk, or a lock "
            "held by another program)"
        )
        return JSONResponse({"detail": detail}, status_code=503)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        problems = [
            {"field": ".".join(str(p) for p in error["loc"]), "message": error["msg"]}
            for error in exc.errors()
        ]
        return JSONResponse({"detail": "invalid request", "problems": problems}, status_code=422)

    @app.websocket("/ws/live")
    async def live_stream(websocket: WebSocket, token: str = "") -> None:
        """Live telemetry and events (server.live), after authentication.

        Browsers cannot set headers on a websocket, so the bearer token comes as the ``token``
        query parameter (served over TLS by the reverse proxy). A bad token closes the
        connection with code 1008 before it is accepted.
        """
        engine = websocket.app.state.engine
        principal = principal_for(engine, token) if token else None
        if principal is None:
            await websocket.close(code=1008, reason="authentication required")
            return
        await websocket.accept()
        live: LiveBroadcaster = websocket.app.state.live
        client = live.subscribe()
        try:
            while True:
                await client.wake.wait()
                for message in client.take():
                    await websocket.send_json(message)
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            live.unsubscribe(client)

    @app.get(f"{API}/health", tags=["health"])
    def health(request: Request) -> dict[str, Any]:
        """Whether the console can move the robot and record: worker alive and beating,
        telemetry fresh, database reachable.

        No authentication (for load balancers and the login page). ``status`` is ``ok`` only
        when the worker is alive, its newest telemetry row is under 0.5 s old (the row's own
        host-monotonic time) and a query on the database succeeds.
        """
        link: WorkerLink = request.app.state.link
        worker = link.health()
        row = link.latest_telemetry()
        telemetry_age = None
        if row is not None:
            telemetry_age = round(time.monotonic() - float(row["mono_s"][0]), 4)
        heartbeat = None if worker.heartbeat_age_s == float("inf") else worker.heartbeat_age_s
        database_error = None
        try:
            with request.app.state.engine.connect() as connection:
                connection.exec_driver_sql("SELECT 1")
        except Exception as exc:  # reported, never raised: health must answer
            database_error = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
        recorder: Recorder = request.app.state.recorder
        stats = recorder.stats
        ok = (
            worker.alive
            and telemetry_age is not None
            and telemetry_age < 0.5
            and database_error is None
        )
        return {
            "status": "ok" if ok else "degraded",
            "worker": {
                "alive": worker.alive,
                "ready": worker.ready,
                "pid": worker.pid,
                "reason": worker.reason,
                "heartbeat_age_s": None if heartbeat is None else round(heartbeat, 4),
                "kernel_preemption": getattr(request.app.state, "kernel_preemption", None),
            },
            "telemetry_age_s": telemetry_age,
            "database": {"reachable": database_error is None, "error": database_error},
            "recorder": {
                "recording_session_id": stats.treatment_id,
                "rows_written": stats.rows_written,
                "rows_lost": stats.lost,
                "write_errors": stats.errors,
            },
            "session": link.session,
            "robot": request.app.state.robot,
            "tracker": settings.tracker,
            "uptime_s": round(time.monotonic() - request.app.state.started_monotonic, 1),
        }

    _serve_web(app)
    return app


WEB_DIR = Path(__file__).resolve().parents[1] / "web"
"""The browser console's static files (served at ``/``; no build step)."""


def _serve_web(app: FastAPI) -> None:
    """Serve ``web/`` at ``/`` after every API route (``/`` gives ``index.html``)."""
    if not (WEB_DIR / "index.html").is_file():
        _log.warning("no browser console in %s: only the API is served", WEB_DIR)
        return

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(WEB_DIR / "index.html", headers=_NO_CACHE)

    app.mount("/", StaticFiles(directory=WEB_DIR), name="web")


_NO_CACHE = {"Cache-Control": "no-cache"}
