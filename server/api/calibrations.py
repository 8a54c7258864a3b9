"""Camera-robot calibrations: make, review (accept or reject), list.

* ``POST /api/v1/calibrations/single-sample`` (admin, operator): the paper's method (SPEC §1,
  eq 2-4) from the robot's and the tracker's present readings: the robot must be at rest
  (TCP within ``STILL_M`` over the last ``STILL_WINDOW_S``) and the coil marker fresh and
  visible; uses the installation's CAD offset of the marker (server.installation).
* ``POST /api/v1/calibrations/imported`` (admin, operator): a ``T_base_cam`` (and optionally
  ``T_tool_marker``) measured elsewhere, e.g. a previous calibration file of this site.
* ``POST /api/v1/calibrations/{id}/accept`` (admin, operator): the calibration becomes the
  one sessions may use until ``valid_until`` (``valid_hours``, default 24); the previously
  accepted one is retired. A multi-pose calibration whose residuals failed its acceptance
  bounds cannot be accepted.
* ``POST /api/v1/calibrations/{id}/reject`` (admin, operator).
* ``GET /api/v1/calibrations`` (``status`` filters), ``GET /api/v1/calibrations/{id}``.

* ``POST /api/v1/calibrations/multi-pose`` (admin, operator; control lock): the robot moves the
  coil through a shell of poses in front of the tracker (server.calibration_runs), then
  ``GET /api/v1/calibrations/runs/{run_id}`` shows its progress and, once solved, the stored
  pending calibration with per-pose residuals and the acceptance verdict.
"""

from __future__ import annotations

import math
from datetime import timedelta
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Query, Request, status
from pydantic import BaseModel, Field, field_validator
from sqlmodel import Session, col, select

from control import frames
from control.calibration import single_sample_calibration
from control.errors import InvalidInput
from control.link import WorkerLink
from control.telemetry import Flag
from server.api.params import Operator, RowId
from server.auth import CurrentPrincipal, Principal
from server.calibration_runs import CalibrationRuns
from server.db.events import append_event
from server.db.models import Calibration, CalibrationStatus, utc_now
from server.installation import Installation
from server.treatments import Conflict, NotFound

router = APIRouter(prefix="/api/v1/calibrations", tags=["calibrations"])

STILL_WINDOW_S = 0.5
"""The robot must have been at rest this long before a single sample [s]."""
STILL_M = 1e-4
"""... moving less than this [m] (0.1 mm) over that window."""
SINGLE_SAMPLE = "single-sample"
IMPORTED = "imported"


def calibration_view(row: Calibration) -> dict[str, Any]:
    """A stored calibration, JSON-ready."""
    return {
        "id": row.id,
        "method": row.method,
        "status": row.status,
        "matrices": row.matrices,
        "residuals": row.residuals,
        "samples": len(row.samples),
        "valid_until": None if row.valid_until is None else row.valid_until.isoformat(),
        "created_at": row.created_at.isoformat(),
        "created_by": row.created_by,
    }


def _store(
    request: Request,
    user: Principal,
    method: str,
    matrices: dict[str, list[list[float]]],
    samples: list[dict[str, Any]],
    residuals: dict[str, Any],
) -> dict[str, Any]:
    with Session(request.app.state.engine) as db:
        row = Calibration(
            method=method,
            samples=samples,
            matrices=matrices,
            residuals=residuals,
            created_by=user.user_id,
        )
        db.add(row)
        db.flush()
        append_event(
            db,
            kind="calibration.created",
            payload={"calibration_id": row.id, "method": method, "residuals": residuals},
            user_id=user.user_id,
        )
        db.commit()
        db.refresh(row)
        return calibration_view(row)


def _marker_matrix(pose7: np.ndarray) -> np.ndarray:
    """``[x, y, z, qw, qx, qy, qz]`` (camera frame) as (4, 4)."""
    rotation = frames.quat_to_matrix(frames.validate_quaternion(pose7[3:], "coil marker"))
    return frames.make_transform(rotation, pose7[:3])


def single_sample_from_rows(rows: np.ndarray, installation: Installation) -> dict[str, Any]:
    """The paper's single sample from the newest telemetry rows (module docstring).

    Raises:
        Conflict: not enough rows, the robot moved, or the coil marker is not fresh and
            visible in the newest row.
    """
    if len(rows) == 0:
        raise Conflict("no telemetry from the worker yet: wait for the robot and tracker")
    span = float(rows["t_s"][-1] - rows["t_s"][0])
    if span < STILL_WINDOW_S * 0.9:
        raise Conflict(f"only {span:.2f} s of telemetry: wait {STILL_WINDOW_S:g} s at rest")
    positions = rows["tcp_pose"][:, :3]
    if not np.isfinite(positions).all():
        raise Conflict("the robot's pose is not available (robot link down?)")
    moved = float(np.max(np.linalg.norm(positions - positions[-1], axis=1)))
    if moved > STILL_M:
        raise Conflict(
            f"the robot moved {moved * 1e3:.2f} mm in the last {STILL_WINDOW_S:g} s (limit "
            f"{STILL_M * 1e3:g} mm): hold it still for a single-sample calibration"
        )
    last = rows[-1]
    flags = int(last["flags"])
    needed = Flag.TRACKING_FRESH | Flag.COIL_VISIBLE
    if flags & needed != needed or not np.isfinite(last["coil_marker"]).all():
        raise Conflict("the coil marker is not visible in a fresh tracker frame: clear its view")
    T_base_tool = frames.ur_pose_to_matrix(last["tcp_pose"], "tcp_pose")
    T_cam_marker = _marker_matrix(np.asarray(last["coil_marker"], dtype=float))
    made = single_sample_calibration(
        T_base_tool @ installation.T_tool_flange,
        installation.T_flange_tool,
        T_cam_marker,
        frames.invert(installation.T_tool_marker),
    )
    return {
        "matrices": {
            "T_base_cam": made.T_base_cam.tolist(),
            "T_tool_marker": installation.T_tool_marker.tolist(),
        },
        "samples": [
            {
                "T_base_tool": T_base_tool.tolist(),
                "T_cam_marker": T_cam_marker.tolist(),
                "t_s": float(last["t_s"]),
                "tracker_frame": int(last["tracker_frame"]),
            }
        ],
        "residuals": {
            "note": "one sample has no residual: its tracker noise goes into every target "
            "(SPEC §1); prefer the multi-pose calibration"
        },
    }


@router.post("/single-sample", status_code=status.HTTP_201_CREATED)
def create_single_sample(request: Request, user: Operator) -> dict[str, Any]:
    """The paper's single-sample calibration from the present readings (409 if not at rest
    or the coil marker is not seen)."""
    link: WorkerLink = request.app.state.link
    latest = link.latest_telemetry()
    if latest is None:
        raise Conflict("no telemetry from the worker yet: wait for the robot and tracker")
    newest = int(latest["seq"][0])
    rows = link.telemetry_since(max(newest - int(STILL_WINDOW_S * 500), 0)).rows
    made = single_sample_from_rows(rows, request.app.state.installation)
    return _store(
        request, user, SINGLE_SAMPLE, made["matrices"], made["samples"], made["residuals"]
    )


def _matrix(value: list[list[float]], name: str) -> list[list[float]]:
    if len(value) != 4 or any(len(row) != 4 for row in value):
        raise ValueError(f"{name} must be a 4x4 matrix (list of 4 rows of 4 numbers)")
    if not all(math.isfinite(v) for row in value for v in row):
        raise ValueError(f"{name} must hold finite numbers")
    try:
        frames.validate_transform(np.array(value), name)
    except InvalidInput as exc:
        raise ValueError(str(exc)) from None
    return value


class ImportedCalibration(BaseModel):
    """A calibration measured elsewhere (rigid 4x4 transforms, metres)."""

    T_base_cam: list[list[float]]
    T_tool_marker: list[list[float]] | None = None
    source: str = Field(default="", max_length=200, examples=["calibration of 2026-12-01"])

    @field_validator("T_base_cam")
    @classmethod
    def _base_cam(cls, value: list[list[float]]) -> list[list[float]]:
        return _matrix(value, "T_base_cam")

    @field_validator("T_tool_marker")
    @classmethod
    def _tool_marker(cls, value: list[list[float]] | None) -> list[list[float]] | None:
        return None if value is None else _matrix(value, "T_tool_marker")


class MultiPoseRequest(BaseModel):
    """A robot-driven calibration from the robot's present pose (module docstring)."""

    no_subject_confirmed: bool = Field(
        description="the operator confirms that no person is in the chair or within reach "
        "(SAFETY.md req 6: no motion toward a subject without a valid calibration)",
        examples=[True],
    )
    poses: int = Field(default=15, ge=6, le=40)
    distance_m: float = Field(
        default=0.3, gt=0.05, le=1.0, description="shell centre ahead of the coil along its axis"
    )
    speed_mps: float = Field(default=0.05, gt=0.0, le=0.1, description="TCP speed cap [m/s]")
    seed: int = Field(default=0, ge=0, le=2**31 - 1, description="seed of the pose shell")


@router.post("/multi-pose", status_code=status.HTTP_202_ACCEPTED)
def start_multi_pose(body: MultiPoseRequest, request: Request, user: Operator) -> dict[str, Any]:
    """Move the coil through shell poses in front of the tracker and solve AX = ZB (needs the
    control lock; follow it at ``GET /api/v1/calibrations/runs/{run_id}``)."""
    if not body.no_subject_confirmed:
        raise Conflict(
            "confirm that no one is in the chair (no_subject_confirmed: true): the calibration "
            "moves the robot without knowing where a head is"
        )
    request.app.state.control_lock.require_motion(user)
    runs: CalibrationRuns = request.app.state.calibration_runs
    return runs.start(
        user, poses=body.poses, distance_m=body.distance_m, seed=body.seed, speed_mps=body.speed_mps
    )


@router.get("/runs/{run_id}")
def get_run(run_id: RowId, request: Request, user: CurrentPrincipal) -> dict[str, Any]:
    """A calibration run's progress (stage, pose k of n, samples, skipped poses, and the stored
    calibration's id with per-pose residuals once solved)."""
    runs: CalibrationRuns = request.app.state.calibration_runs
    return runs.view(run_id)


@router.post("/imported", status_code=status.HTTP_201_CREATED)
def create_imported(body: ImportedCalibration, request: Request, user: Operator) -> dict[str, Any]:
    """Store a calibration measured elsewhere (pending until accepted)."""
    matrices = {"T_base_cam": body.T_base_cam}
    if body.T_tool_marker is not None:
        matrices["T_tool_marker"] = body.T_tool_marker
    return _store(request, user, IMPORTED, matrices, [], {"source": body.source})


class Acceptance(BaseModel):
    """How long an accepted calibration stays valid."""

    valid_hours: float = Field(default=24.0, gt=0.0, le=24.0 * 30, examples=[24.0])


def _calibration(db: Session, calibration_id: int) -> Calibration:
    row = db.get(Calibration, calibration_id)
    if row is None:
        raise NotFound(f"no calibration with id {calibration_id}")
    return row


@router.post("/{calibration_id}/accept")
def accept(
    calibration_id: RowId, request: Request, user: Operator, body: Acceptance | None = None
) -> dict[str, Any]:
    """Accept a pending calibration; the one accepted before is retired."""
    hours = (body or Acceptance()).valid_hours
    with Session(request.app.state.engine) as db:
        row = _calibration(db, calibration_id)
        if row.status != CalibrationStatus.PENDING.value:
            raise Conflict(f"calibration {calibration_id} is {row.status}; only pending ones")
        verdict = row.residuals.get("verdict")
        if isinstance(verdict, dict) and not verdict.get("accepted", True):
            reasons = "; ".join(verdict.get("reasons", []))
            raise Conflict(f"calibration {calibration_id} failed its acceptance bounds: {reasons}")
        for old in db.exec(
            select(Calibration).where(Calibration.status == CalibrationStatus.ACCEPTED.value)
        ):
            old.status = CalibrationStatus.RETIRED.value
            db.add(old)
        row.status = CalibrationStatus.ACCEPTED.value
        row.valid_until = utc_now() + timedelta(hours=hours)
        db.add(row)
        append_event(
            db,
            kind="calibration.accepted",
            payload={"calibration_id": calibration_id, "valid_hours": hours},
            user_id=user.user_id,
        )
        db.commit()
        db.refresh(row)
        return calibration_view(row)


@router.post("/{calibration_id}/reject")
def reject(calibration_id: RowId, request: Request, user: Operator) -> dict[str, Any]:
    """Reject a pending or accepted calibration (it can no longer be used)."""
    with Session(request.app.state.engine) as db:
        row = _calibration(db, calibration_id)
        if row.status not in (CalibrationStatus.PENDING.value, CalibrationStatus.ACCEPTED.value):
            raise Conflict(f"calibration {calibration_id} is {row.status} already")
        row.status = CalibrationStatus.REJECTED.value
        db.add(row)
        append_event(
            db,
            kind="calibration.rejected",
            payload={"calibration_id": calibration_id},
            user_id=user.user_id,
        )
        db.commit()
        db.refresh(row)
        return calibration_view(row)


@router.get("")
def list_calibrations(
    request: Request,
    user: CurrentPrincipal,
    status_is: Annotated[CalibrationStatus | None, Query(alias="status")] = None,
) -> list[dict[str, Any]]:
    """Calibrations, newest first."""
    with Session(request.app.state.engine) as db:
        query = select(Calibration).order_by(col(Calibration.id).desc())
        if status_is is not None:
            query = query.where(Calibration.status == status_is.value)
        return [calibration_view(c) for c in db.exec(query)]


@router.get("/{calibration_id}")
def get_calibration(
    calibration_id: RowId, request: Request, user: CurrentPrincipal
) -> dict[str, Any]:
    """One calibration, or 404."""
    with Session(request.app.state.engine) as db:
        return calibration_view(_calibration(db, calibration_id))
