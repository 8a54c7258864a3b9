"""A session as a BIDS-like folder (zip): coil positions as TSV with a JSON sidecar, events.

BIDS has no released TMS modality yet; this follows the layout and conventions of BIDS (raw
dataset, ``sub-``/``ses-`` entities, TSV with ``n/a`` for missing values, JSON sidecars with
units and descriptions) and of the TMS extension proposal's coil-position sidecar
(``CoilDriver``: ``robot``), so that tools reading BIDS find what they expect:

```
dataset_description.json
participants.tsv
sub-<code>/ses-<id>/tms/sub-<code>_ses-<id>_coilpos.tsv     onset [s] and the coil, target,
sub-<code>/ses-<id>/tms/sub-<code>_ses-<id>_coilpos.json    errors and forces (SI units)
sub-<code>/ses-<id>/tms/sub-<code>_ses-<id>_events.tsv      onset, duration, trial_type
```

``events.tsv`` holds the worker's events (state changes, plans, safety trips: they carry the
robot clock the telemetry's ``t_s`` uses); the session's audit entries (who confirmed, who
stopped) are in the event log (``GET /api/v1/sessions/{id}/events``).

The subject label is the pseudonymous code with characters BIDS does not allow in a label
removed. Positions are in the robot base frame (``CoordinateSystem`` says so); the sidecar
also names the calibration, registration and target the session used.
"""

from __future__ import annotations

import csv
import io
import json
import re
import zipfile
from typing import Any

from sqlalchemy import Engine
from sqlmodel import Session

from control.errors import InvalidInput
from server.db.models import Calibration, Subject, Target, TreatmentSession
from server.review import (
    Selection,
    export_rows,
    require_session,
    resolve_fields,
    session_events,
    session_rows,
)

BIDS_VERSION = "1.10.0"
FIELDS = (
    "tcp_pose",
    "target_pose",
    "e_m",
    "e_n_m",
    "e_p_m",
    "theta_rad",
    "force_cmd_n",
    "force_meas_n",
    "tau_over_fc_m",
    "session_state",
    "phase",
    "flags",
)
"""The coil-position table's columns (server.review names; seq and t_s come first)."""
DEFAULT_RATE_HZ = 50.0


def label(code: str) -> str:
    """A BIDS label (letters and digits only) from a subject code."""
    cleaned = re.sub(r"[^A-Za-z0-9]", "", code)
    if not cleaned:
        raise InvalidInput(f"subject code {code!r} has no letter or digit for a BIDS label")
    return cleaned


def _tsv(rows: list[list[Any]]) -> str:
    buffer = io.StringIO()
    csv.writer(buffer, delimiter="\t", lineterminator="\n").writerows(rows)
    return buffer.getvalue()


def bids_archive(engine: Engine, treatment_id: int, rate_hz: float = DEFAULT_RATE_HZ) -> bytes:
    """The zip of the session's BIDS-like folder (module docstring).

    Raises:
        UnknownSession: no such session.
        InvalidInput: a bad ``rate_hz`` (0 < rate ≤ 500 Hz).
    """
    selection = Selection(rate_hz=rate_hz)
    with Session(engine) as db:
        treatment: TreatmentSession = require_session(db, treatment_id)
        subject = db.get(Subject, treatment.subject_id)
        calibration_id = treatment.calibration_id
        calibration = None if calibration_id is None else db.get(Calibration, calibration_id)
        target = None if treatment.target_id is None else db.get(Target, treatment.target_id)
        events = session_events(db, treatment_id)
    sub = label(subject.code if subject is not None else f"{treatment.subject_id}")
    ses = f"{treatment_id}"
    stem = f"sub-{sub}/ses-{ses}/tms/sub-{sub}_ses-{ses}"
    columns = resolve_fields(list(FIELDS))
    rows = session_rows(engine, treatment_id, selection)
    text = "".join(export_rows(rows, list(FIELDS), fmt="tsv"))
    lines = text.splitlines()
    t0: float | None = None
    table = ["onset\t" + lines[0]]
    for line in lines[1:]:
        t_s = float(line.split("\t", 2)[1])
        t0 = t_s if t0 is None else t0
        table.append(f"{t_s - t0:.6f}\t{line}")
    sidecar = {
        "CoilDriver": "robot",
        "CoilDriverDescription": "UR5e holding the coil under hybrid position/force control "
        "(CoilPilot); adhesion force and head-motion compensation as recorded",
        "SamplingFrequency": rate_hz,
        "CoordinateSystem": "robot base frame (x, y, z in m; rotation vectors in rad)",
        "CoordinateUnits": "m",
        "StartTime": 0.0,
        "Columns": {
            "onset": {"Description": "time since the first row", "Units": "s"},
            **{
                column.name: {
                    "Description": f"telemetry field {column.field}"
                    + ("" if column.index is None else f"[{column.index}]"),
                    **({"Units": column.unit} if column.unit else {}),
                }
                for column in columns
            },
        },
        "SessionId": treatment_id,
        "Outcome": treatment.outcome,
        "Interrupted": treatment.interrupted,
        "StartedAt": None if treatment.started_at is None else treatment.started_at.isoformat(),
        "EndedAt": None if treatment.ended_at is None else treatment.ended_at.isoformat(),
        "Calibration": None
        if calibration is None
        else {"id": calibration.id, "method": calibration.method, "status": calibration.status},
        "Target": None
        if target is None
        else {"id": target.id, "label": target.label, "method": target.method},
        "GeneratedBy": [{"Name": "CoilPilot"}],
    }
    event_rows: list[list[Any]] = [["onset", "duration", "trial_type", "value"]]
    for event in events:  # the worker's events carry the robot clock of the telemetry
        t_s = event.get("payload", {}).get("t_s")
        if t_s is None or t0 is None:
            continue
        message = str(event.get("payload", {}).get("message", "")).replace("\t", " ")
        event_rows.append([f"{float(t_s) - t0:.6f}", "0", event["kind"], message or "n/a"])
    description = {
        "Name": f"CoilPilot session {treatment_id}",
        "BIDSVersion": BIDS_VERSION,
        "DatasetType": "raw",
        "GeneratedBy": [{"Name": "CoilPilot"}],
    }
    archive = io.BytesIO()
    with zipfile.ZipFile(archive, "w", compression=zipfile.ZIP_DEFLATED) as zipped:
        zipped.writestr("dataset_description.json", json.dumps(description, indent=2))
        zipped.writestr("participants.tsv", _tsv([["participant_id"], [f"sub-{sub}"]]))
        zipped.writestr(f"{stem}_coilpos.tsv", "\n".join(table) + "\n")
        zipped.writestr(f"{stem}_coilpos.json", json.dumps(sidecar, indent=2, allow_nan=False))
        zipped.writestr(f"{stem}_events.tsv", _tsv(event_rows))
    return archive.getvalue()
