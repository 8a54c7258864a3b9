"""Review of recorded treatment sessions: telemetry export, overview, report and events.

Every role reads (admin, operator, reviewer, integration); docs/review.md has the columns,
units and the report's definitions.

* ``GET /api/v1/sessions/{session_id}/telemetry?format=csv|json&t_from=&t_to=&every=&rate_hz=
  &fields=``: the rows, streamed (CSV as the download ``session-<id>.csv``);
* ``GET /api/v1/sessions/{session_id}/overview?points=``: min/max envelope of the whole
  session in at most ``points`` spans, for plotting;
* ``GET /api/v1/sessions/{session_id}/report``: the summary figures;
* ``GET /api/v1/sessions/{session_id}/events``: the session's event-log entries.
* ``POST /api/v1/sessions/{session_id}/export/tickets``: a one-time download link for an
  export (CSV, TSV, JSON or the BIDS zip), valid 60 s; ``GET .../export/download?ticket=``
  (no bearer token: the ticket is the credential) streams that file once, as an attachment.

404 for an unknown session; 422 for a bad parameter, naming it and what is allowed.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Annotated, Any, cast

from fastapi import APIRouter, HTTPException, Query, Request, status
from fastapi.responses import Response, StreamingResponse
from pydantic import BaseModel, Field
from sqlalchemy import Engine
from sqlmodel import Session

from control.errors import InvalidInput
from server.api.params import Reader, RowId
from server.auth import principal_for
from server.bids import bids_archive
from server.live import json_safe
from server.review import (
    MAX_POINTS,
    MAX_RATE_HZ,
    MIN_POINTS,
    ExportFormat,
    ExportKind,
    ExportRequest,
    ExportTickets,
    Selection,
    TicketRefused,
    UnknownSession,
    export_rows,
    overview_message,
    require_session,
    resolve_fields,
    session_events,
    session_report,
    session_rows,
)

router = APIRouter(prefix="/api/v1/sessions", tags=["review"])

_NOT_FOUND = {
    "description": "No treatment session with this id.",
    "content": {"application/json": {"example": {"detail": "no treatment session with id 7"}}},
}
_BAD_PARAMETER = {
    "description": "A parameter is not allowed; the message names it and what is allowed.",
    "content": {
        "application/json": {
            "example": {"detail": "fields: unknown 'e_mm'; allowed: seq, t_s, mono_s, ..."}
        }
    },
}
_CSV_EXAMPLE = (
    "seq,t_s,phase,flags,e_m,force_meas_n\n"
    "1200,102.4,contact,TRACKING_FRESH|HEAD_VISIBLE|COIL_VISIBLE|IN_CONTACT|FORCE_MODE,"
    "0.0021,9.87\n"
    "1201,102.402,approach,TRACKING_FRESH,,\n"
)
_JSON_EXAMPLE = {
    "columns": ["seq", "t_s", "phase", "flags", "e_m", "force_meas_n"],
    "units": {"seq": "1", "t_s": "s", "phase": None, "flags": None, "e_m": "m",
              "force_meas_n": "N"},
    "rows": [[1200, 102.4, "contact", ["TRACKING_FRESH", "IN_CONTACT", "FORCE_MODE"], 0.0021,
              9.87], [1201, 102.402, "approach", ["TRACKING_FRESH"], None, None]],
}  # fmt: skip
_REPORT_EXAMPLE = {
    "treatment_id": 7,
    "state": "done",
    "outcome": "completed",
    "interrupted": False,
    "duration_s": 1800.0,
    "contact_time_s": 1712.4,
    "time_to_e_below_3mm_s": 2.31,
    "final_e_m": 0.0012,
    "force_time_integral_n_s": 17150.2,
    "max_contact_force_n": 21.7,
    "max_contact_force_filtered_n": 20.9,
    "samples_stored": 899_500,
    "samples_missing": 500,
    "sequence_gaps": [{"seq_first": 41_000, "seq_last": 41_499, "samples": 500}],
    "lossy": True,
    "notes": ["telemetry is incomplete: 500 of 900000 samples missing in 1 gap(s) ..."],
}


@contextlib.contextmanager
def _http_errors() -> Iterator[None]:
    """UnknownSession, TicketRefused -> 404, InvalidInput (a bad parameter) -> 422, with the
    message."""
    try:
        yield
    except (UnknownSession, TicketRefused) as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from None
    except InvalidInput as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None


MAX_TIME_S = 1e9
"""Window bounds [s] of a telemetry selection: ±31 years of robot time (anything beyond is a
mistake, refused rather than silently read as "all")."""
MAX_EVERY = 1_000_000_000
"""The largest decimation step of a selection."""


@router.get(
    "/{session_id}/telemetry",
    responses={
        200: {
            "description": "The rows, streamed: CSV (a download) or JSON.",
            "content": {
                "text/csv": {"example": _CSV_EXAMPLE},
                "application/json": {"example": _JSON_EXAMPLE},
            },
        },
        404: _NOT_FOUND,
        422: _BAD_PARAMETER,
    },
)
def get_telemetry(
    session_id: RowId,
    request: Request,
    user: Reader,
    output: Annotated[
        ExportFormat, Query(alias="format", description="csv or tsv (downloads) or json")
    ] = "csv",
    t_from: Annotated[
        float | None,
        Query(
            ge=-MAX_TIME_S,
            le=MAX_TIME_S,
            allow_inf_nan=False,
            description="first t_s to include [s]",
            examples=[100.0],
        ),
    ] = None,
    t_to: Annotated[
        float | None,
        Query(
            ge=-MAX_TIME_S,
            le=MAX_TIME_S,
            allow_inf_nan=False,
            description="last t_s to include [s]",
            examples=[160.0],
        ),
    ] = None,
    every: Annotated[
        int | None,
        Query(ge=1, le=MAX_EVERY, description="keep every N-th row of the range", examples=[10]),
    ] = None,
    rate_hz: Annotated[
        float | None,
        Query(
            gt=0,
            le=MAX_RATE_HZ,
            allow_inf_nan=False,
            description="or keep one row per 1/rate_hz period [Hz]",
            examples=[50.0],
        ),
    ] = None,
    fields: Annotated[
        str | None,
        Query(
            description="comma-separated column names or vector fields (tcp_pose, ...); "
            "seq and t_s always come first",
            examples=["e_m,force_meas_n,tcp_pose"],
        ),
    ] = None,
) -> StreamingResponse:
    """The session's telemetry rows (every column SI, unit in its name), streamed."""
    with _http_errors():
        selection = Selection(t_from=t_from, t_to=t_to, every=every, rate_hz=rate_hz)
        columns = None if fields is None else tuple(fields.split(","))
        return _rows_response(request.app.state.engine, session_id, selection, columns, output)


def _rows_response(
    engine: Engine,
    session_id: int,
    selection: Selection,
    fields: tuple[str, ...] | None,
    output: ExportFormat,
) -> StreamingResponse:
    """The rows of ``selection`` as a streamed CSV/TSV download or JSON."""
    blocks = session_rows(engine, session_id, selection)
    chunks = export_rows(blocks, fields, fmt=output)
    if output in ("csv", "tsv"):
        media = "text/csv" if output == "csv" else "text/tab-separated-values"
        return StreamingResponse(
            chunks,
            media_type=f"{media}; charset=utf-8",
            headers={
                "Content-Disposition": f'attachment; filename="session-{session_id}.{output}"'
            },
        )
    return StreamingResponse(chunks, media_type="application/json")


@router.get(
    "/{session_id}/overview",
    responses={
        200: {
            "description": "Per span: seq and time range, samples, min/max of every column.",
            "content": {
                "application/json": {
                    "example": {
                        "treatment_id": 7,
                        "points": 2,
                        "t_first_s": [100.0, 110.0],
                        "t_last_s": [109.998, 119.998],
                        "samples": [5000, 5000],
                        "min": {"force_meas_n": [4.1, 9.2]},
                        "max": {"force_meas_n": [10.3, 11.0]},
                    }
                }
            },
        },
        404: _NOT_FOUND,
    },
)
def get_overview(
    session_id: RowId,
    request: Request,
    user: Reader,
    points: Annotated[
        int,
        Query(ge=MIN_POINTS, le=MAX_POINTS, description="most spans returned", examples=[500]),
    ] = 500,
) -> dict[str, Any]:
    """The whole session as a min/max envelope of at most ``points`` spans (from the chunk
    summaries: cheap for any length)."""
    with Session(request.app.state.engine) as db, _http_errors():
        result: dict[str, Any] = json_safe(overview_message(db, session_id, points))
        return result


@router.get(
    "/{session_id}/report",
    responses={
        200: {"content": {"application/json": {"example": _REPORT_EXAMPLE}}},
        404: _NOT_FOUND,
    },
)
def get_report(session_id: RowId, request: Request, user: Reader) -> dict[str, Any]:
    """The session's summary figures (None where not computable, the reason in ``notes``)."""
    with _http_errors():
        result: dict[str, Any] = json_safe(session_report(request.app.state.engine, session_id))
        return result


@router.get(
    "/{session_id}/events",
    responses={
        200: {
            "content": {
                "application/json": {
                    "example": [
                        {
                            "id": 412,
                            "t_utc": "2025-03-04T10:21:07.123456+00:00",
                            "t_mono_ns": 81_234_000_000,
                            "user_id": 2,
                            "kind": "safety.trip",
                            "payload": {"kind": "force_abort", "value_n": 46.2},
                            "hash": "9f2c...",
                        }
                    ]
                }
            }
        },
        404: _NOT_FOUND,
    },
)
def get_events(session_id: RowId, request: Request, user: Reader) -> list[dict[str, Any]]:
    """The session's event-log entries in chain order."""
    with Session(request.app.state.engine) as db, _http_errors():
        return session_events(db, session_id)


@router.get(
    "/{session_id}/export/bids",
    responses={
        200: {"description": "A zip of the BIDS-like folder.", "content": {"application/zip": {}}},
        404: _NOT_FOUND,
        422: _BAD_PARAMETER,
    },
)
def get_bids(
    session_id: RowId,
    request: Request,
    user: Reader,
    rate_hz: Annotated[
        float,
        Query(gt=0, le=MAX_RATE_HZ, allow_inf_nan=False, description="rows per second [Hz]"),
    ] = 50.0,
) -> Response:
    """The session as a BIDS-like folder (server.bids): coil positions TSV + JSON sidecar
    (``CoilDriver: robot``), events TSV, dataset description."""
    with _http_errors():
        return _bids_response(request.app.state.engine, session_id, rate_hz)


def _bids_response(engine: Engine, session_id: int, rate_hz: float) -> Response:
    return Response(
        bids_archive(engine, session_id, rate_hz),
        media_type="application/zip",
        headers={"Content-Disposition": f'attachment; filename="session-{session_id}-bids.zip"'},
    )


# --------------------------------------------------------------------------- download tickets

BIDS_RATE_HZ = 50.0
"""The BIDS export's rate when the ticket does not give one [Hz]."""


class NewTicket(BaseModel):
    """What the download link will download (the parameters of ``GET .../telemetry``, or
    ``format: bids`` with ``rate_hz``)."""

    format: ExportKind = "csv"
    t_from: float | None = Field(
        default=None, ge=-MAX_TIME_S, le=MAX_TIME_S, allow_inf_nan=False, description="[s]"
    )
    t_to: float | None = Field(
        default=None, ge=-MAX_TIME_S, le=MAX_TIME_S, allow_inf_nan=False, description="[s]"
    )
    every: int | None = Field(default=None, ge=1, le=MAX_EVERY)
    rate_hz: float | None = Field(default=None, gt=0, le=MAX_RATE_HZ, allow_inf_nan=False)
    fields: str | None = Field(default=None, description="comma-separated, as for /telemetry")


def _tickets(request: Request) -> ExportTickets:
    """The app's ticket store (``app.state.export_tickets``, made by server.app)."""
    return cast(ExportTickets, request.app.state.export_tickets)


@router.post(
    "/{session_id}/export/tickets",
    status_code=status.HTTP_201_CREATED,
    responses={
        201: {
            "content": {
                "application/json": {
                    "example": {
                        "url": "/api/v1/sessions/7/export/download?ticket=Zx...",
                        "filename": "session-7.csv",
                        "expires_in_s": 60,
                    }
                }
            }
        },
        404: _NOT_FOUND,
        422: _BAD_PARAMETER,
    },
)
def post_ticket(
    session_id: RowId, body: NewTicket, request: Request, user: Reader
) -> dict[str, Any]:
    """A one-time download link for an export of this session: valid 60 s, used once, only
    while the login that made it is valid. The parameters are checked now."""
    engine = request.app.state.engine
    with _http_errors():
        if body.format == "bids":
            selection = Selection(rate_hz=BIDS_RATE_HZ if body.rate_hz is None else body.rate_hz)
            fields = None
        else:
            selection = Selection(
                t_from=body.t_from, t_to=body.t_to, every=body.every, rate_hz=body.rate_hz
            )
            fields = None if body.fields is None else tuple(body.fields.split(","))
            resolve_fields(fields)
        with Session(engine) as db:
            require_session(db, session_id)
    token = _bearer_token(request)
    store = _tickets(request)
    ticket = store.issue(ExportRequest(session_id, body.format, selection, fields), token)
    suffix = "-bids.zip" if body.format == "bids" else f".{body.format}"
    root = request.scope.get("root_path", "")
    return {
        "url": f"{root}/api/v1/sessions/{session_id}/export/download?ticket={ticket}",
        "filename": f"session-{session_id}{suffix}",
        "expires_in_s": int(store.lifetime_s),
    }


def _bearer_token(request: Request) -> str:
    """The bearer token of a request that ``require`` has let through."""
    return request.headers["authorization"].partition(" ")[2].strip()


@router.get(
    "/{session_id}/export/download",
    responses={
        200: {
            "description": "The export as a download (Content-Disposition: attachment).",
            "content": {"text/csv": {}, "application/json": {}, "application/zip": {}},
        },
        401: {"description": "No ticket, or the login that made the link is no longer valid."},
        404: {"description": "The link was used, expired, never made, or is for another "
              "session."},
    },
)  # fmt: skip
def get_download(
    session_id: RowId,
    request: Request,
    ticket: Annotated[
        str, Query(max_length=200, description="the one-time ticket of a download link")
    ] = "",
) -> Response:
    """Stream the export a ticket was made for, once. No bearer token: the ticket is the
    credential (never logged: the server's log shows ``ticket=[redacted]``)."""
    if not ticket:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "a download needs the ticket of a download link: POST "
            f"/api/v1/sessions/{session_id}/export/tickets",
        )
    engine = request.app.state.engine
    with _http_errors():
        export, login_token = _tickets(request).redeem(ticket, session_id)
    if principal_for(engine, login_token) is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "the login that made this download link is no longer valid (logged out, "
            "expired or revoked): log in and export again",
        )
    with _http_errors():
        if export.kind == "bids":
            rate = BIDS_RATE_HZ if export.selection.rate_hz is None else export.selection.rate_hz
            return _bids_response(engine, session_id, rate)
        response = _rows_response(engine, session_id, export.selection, export.fields, export.kind)
    if export.kind == "json":
        response.headers["Content-Disposition"] = (
            f'attachment; filename="session-{session_id}.json"'
        )
    return response
