"""Robot-driven multi-pose calibrations: start a run on the worker, follow it, solve, store.

:meth:`CalibrationRuns.start` makes the shell of poses around the point ``distance_m`` ahead
of the coil (control.calibration_run ``calibration_poses_ahead``) from the robot's present TCP
pose and sends the worker a ``Calibrate``; the worker moves the robot through them at
calibration speed (≤ 100 mm/s, stops on any contact) and reports each pose. A thread follows
the CALIBRATION events: when a run is done it solves AX = ZB from the samples
(control.calibration), checks the residuals against the acceptance bounds, and stores a
pending calibration with every sample, the per-pose residuals and the verdict. Runs are kept
in memory (the stored calibration is the record); a failed or cancelled run says why.

Before the first pose the operator confirms that no one is in the chair: SAFETY.md req 6 (no
motion toward a subject without a valid calibration) — the run itself never knows where a head
is.
"""

from __future__ import annotations

import itertools
import logging
import threading
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from sqlalchemy import Engine
from sqlmodel import Session

from control import calibration as cal
from control import calibration_run as calrun
from control import frames
from control.errors import CoilPilotError
from control.ipc import Calibrate, EventKind
from control.link import WorkerLink
from server.auth import Principal
from server.db.events import append_event
from server.db.models import Calibration
from server.installation import Installation
from server.live import json_safe
from server.treatments import Conflict, NotFound

_log = logging.getLogger("uvicorn.error")

MULTI_POSE = "multi-pose"


@dataclass
class Run:
    """What is known of one run (JSON-ready through :meth:`view`)."""

    run_id: int
    user_id: int
    pose_count: int
    stage: str = "starting"
    pose_index: int = 0
    samples_taken: int = 0
    skipped: int = 0
    message: str = ""
    cause: str | None = None
    calibration_id: int | None = None
    error: str | None = None
    poses: list[dict[str, Any]] = field(default_factory=list)

    def view(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "run_id": self.run_id,
            "stage": self.stage,
            "pose_index": self.pose_index,
            "pose_count": self.pose_count,
            "samples_taken": self.samples_taken,
            "skipped": self.skipped,
            "message": self.message,
            "cause": self.cause,
            "calibration_id": self.calibration_id,
            "error": self.error,
            "poses": self.poses,
        }


def solve(samples: list[dict[str, Any]]) -> tuple[cal.MultiPoseCalibration, cal.CalibrationVerdict]:
    """AX = ZB from the run's samples, and the acceptance verdict."""
    pairs = [
        cal.CalibrationSample(
            np.array(sample["T_base_flange"], dtype=float),
            np.array(sample["T_cam_marker"], dtype=float),
        )
        for sample in samples
    ]
    result = cal.calibrate_robot_world_hand_eye(pairs)
    return result, cal.check_calibration(result)


class CalibrationRuns:
    """Runs on the worker (module docstring). Thread-safe."""

    def __init__(self, engine: Engine, link: WorkerLink, installation: Installation) -> None:
        self._engine, self._link, self._installation = engine, link, installation
        self._runs: dict[int, Run] = {}
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._seq = link.events_since(0)[1]
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start_following(self) -> None:
        """Start the thread that follows the worker's CALIBRATION events."""
        self._thread = threading.Thread(
            target=self._pump, name="coilpilot-calibration", daemon=True
        )
        self._thread.start()

    def stop_following(self) -> None:
        """Stop the thread. Safe to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def start(
        self,
        who: Principal,
        *,
        poses: int,
        distance_m: float,
        seed: int,
        speed_mps: float,
    ) -> dict[str, Any]:
        """Start a run from the robot's present pose; returns its view.

        Raises:
            Conflict: no robot pose yet; CommandRefused: the worker refused (its reason);
            InvalidInput: the poses cannot be made from here (the message says why).
        """
        row = self._link.latest_telemetry()
        if row is None or not np.isfinite(row["tcp_pose"][0]).all():
            raise Conflict("no robot pose yet: wait for the robot")
        T_base_tool = frames.ur_pose_to_matrix(row["tcp_pose"][0], "tcp_pose")
        T_tool_flange = self._installation.T_tool_flange
        T_poses = calrun.calibration_poses_ahead(
            T_base_tool,
            poses,
            np.random.default_rng(seed),
            distance_m,
            T_tool_flange=T_tool_flange,
        )
        params = replace(
            calrun.CalibrationRunParams(),
            speed_mps=speed_mps,
            coil_tool=self._installation.coil_tool,
        )
        run = Run(next(self._ids), who.user_id, poses)
        with self._lock:
            self._runs[run.run_id] = run
        self._link.request(Calibrate(run.run_id, T_poses, T_tool_flange, params))
        with Session(self._engine) as db:
            append_event(
                db,
                kind="calibration.run_started",
                payload={
                    "run_id": run.run_id,
                    "poses": poses,
                    "distance_m": distance_m,
                    "seed": seed,
                    "speed_mps": speed_mps,
                },
                user_id=who.user_id,
            )
            db.commit()
        return self.view(run.run_id)

    def view(self, run_id: int) -> dict[str, Any]:
        """One run's progress.

        Raises:
            NotFound: no such run since the server started.
        """
        with self._lock:
            run = self._runs.get(run_id)
            if run is None:
                raise NotFound(f"no calibration run {run_id} since the server started")
            view: dict[str, Any] = json_safe(run.view())
            return view

    def _pump(self) -> None:
        while not self._stop.wait(0.05):
            try:
                self.follow()
            except Exception:  # keep following; the failure is in the log
                _log.exception("calibration run follower failed; retrying")

    def follow(self) -> None:
        """Take the CALIBRATION events that arrived (also called by tests)."""
        events, self._seq = self._link.events_since(self._seq)
        for _, event in events:
            if event.kind is not EventKind.CALIBRATION:
                continue
            data = event.data
            with self._lock:
                run = self._runs.get(int(data.get("run_id", -1)))
                if run is None:
                    continue
                run.stage = str(data.get("stage", run.stage))
                run.pose_index = int(data.get("pose_index", run.pose_index))
                run.samples_taken = int(data.get("samples_taken", run.samples_taken))
                run.skipped = int(data.get("skipped_count", run.skipped))
                run.message = event.message
                if "cause" in data:
                    run.cause = data.get("cause")
            if data.get("stage") == calrun.CalibrationStage.DONE.value and "samples" in data:
                self._store(run, list(data["samples"]), list(data.get("skipped", [])))

    def _store(self, run: Run, samples: list[dict[str, Any]], skipped: list[Any]) -> None:
        try:
            result, verdict = solve(samples)
        except CoilPilotError as exc:
            with self._lock:
                run.error = f"the calibration could not be solved: {exc}"
            return
        T_tool_marker = self._installation.T_tool_flange @ result.T_flange_marker
        residuals = {
            "residuals_mm": [round(float(v), 4) for v in result.residuals_mm],
            "residuals_deg": [round(float(v), 4) for v in result.residuals_deg],
            "rms_mm": round(float(result.rms_mm), 4),
            "rms_deg": round(float(result.rms_deg), 4),
            "outliers": [bool(v) for v in result.outliers],
            "converged": bool(result.converged),
            "skipped": skipped,
            "verdict": {"accepted": verdict.accepted, "reasons": list(verdict.reasons)},
        }
        with Session(self._engine) as db:
            row = Calibration(
                method=MULTI_POSE,
                samples=samples,
                matrices={
                    "T_base_cam": result.T_base_cam.tolist(),
                    "T_flange_marker": result.T_flange_marker.tolist(),
                    "T_tool_marker": T_tool_marker.tolist(),
                },
                residuals=residuals,
                created_by=run.user_id,
            )
            db.add(row)
            db.flush()
            append_event(
                db,
                kind="calibration.created",
                payload={
                    "calibration_id": row.id,
                    "method": MULTI_POSE,
                    "run_id": run.run_id,
                    "rms_mm": residuals["rms_mm"],
                    "rms_deg": residuals["rms_deg"],
                    "accepted_by_bounds": verdict.accepted,
                },
                user_id=run.user_id,
            )
            db.commit()
            with self._lock:
                run.calibration_id = row.id
                run.poses = [
                    {
                        "pose_index": sample["pose_index"],
                        "residual_mm": round(float(result.residuals_mm[i]), 4),
                        "residual_deg": round(float(result.residuals_deg[i]), 4),
                        "spread_mm": sample.get("spread_mm"),
                    }
                    for i, sample in enumerate(samples)
                ]
