"""The container's health check: does the console answer ``GET /api/v1/health``?

Run by Docker (``HEALTHCHECK`` in the Dockerfile) inside the console's container, with the
standard library only. Exit 0 when the console answers HTTP 200 with its health JSON, 1
otherwise; one line says what was seen (``docker inspect`` shows it).

"Healthy" means the console serves: the reverse proxy waits for it, and an operator can
then open the console and read *why* it is ``degraded`` (robot unreachable, worker stopped,
stale telemetry, database error) on its health page. ``--require-ok`` makes ``degraded``
unhealthy too, for a monitor that should alarm on it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import urllib.error
import urllib.request
from collections.abc import Sequence

TIMEOUT_S = 4.0
"""Docker's own timeout for the check is 5 s (Dockerfile): answer before it."""


def check(url: str, *, require_ok: bool, timeout_s: float = TIMEOUT_S) -> tuple[bool, str]:
    """Whether the console at ``url`` is healthy, and the line that says why."""
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as response:
            body = json.loads(response.read(1_000_000))
    except urllib.error.HTTPError as exc:
        return False, f"unhealthy: {url} answered HTTP {exc.code}"
    except (OSError, ValueError) as exc:
        return False, f"unhealthy: {url} did not answer with its health JSON ({exc})"
    status = body.get("status") if isinstance(body, dict) else None
    if status not in ("ok", "degraded"):
        return False, f"unhealthy: {url} answered without a status ({str(body)[:200]})"
    worker = body.get("worker") or {}
    line = (
        f"{status}: worker alive {worker.get('alive')}, telemetry age "
        f"{body.get('telemetry_age_s')} s, database reachable "
        f"{(body.get('database') or {}).get('reachable')}, robot {body.get('robot')}"
    )
    if status == "degraded" and require_ok:
        return False, f"unhealthy (--require-ok): {line}"
    return True, line


def main(argv: Sequence[str] | None = None) -> int:
    """Check ``http://127.0.0.1:$COILPILOT_PORT/api/v1/health``; print one line; 0 or 1."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--require-ok", action="store_true", help="degraded is unhealthy too")
    parser.add_argument("--url", default=None, help="health URL (default: this container's)")
    args = parser.parse_args(argv)
    port = os.environ.get("COILPILOT_PORT", "8000")
    url = args.url or f"http://127.0.0.1:{port}/api/v1/health"
    healthy, line = check(url, require_ok=args.require_ok)
    sys.stdout.write(line + "\n")
    return 0 if healthy else 1


if __name__ == "__main__":
    sys.exit(main())
