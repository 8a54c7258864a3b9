"""``python -m sim.ur_emulator``: a standalone emulated UR controller with the twin behind it.

Serves the dashboard (29999), script (30003) and RTDE (30004) ports on ``--host`` until
interrupted (SIGINT or SIGTERM); any ur_rtde 1.6.5 program can connect to it.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

from control.errors import InvalidInput
from sim.twin import TwinParams
from sim.ur_emulator.server import EmulatorConfig, UREmulator

_log = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    """The command-line options (also used by ``coilpilot ur-emulator``)."""
    parser = argparse.ArgumentParser(
        prog="ur-emulator",
        description="Emulated UR e-Series controller (dashboard, script and RTDE ports) "
        "fronting the MuJoCo twin, for the unmodified ur_rtde 1.6.5 client.",
    )
    parser.add_argument("--host", default="127.0.0.2", help="loopback address to serve on")
    parser.add_argument(
        "--polyscope-version",
        default=EmulatorConfig.polyscope_version,
        help="reported PolyScope version major.minor.bugfix.build (default %(default)s)",
    )
    parser.add_argument("--seed", type=int, default=0, help="twin seed (F/T and tracker errors)")
    parser.add_argument(
        "--capture-dir",
        type=Path,
        default=None,
        help="directory to write the received program and the RTDE recipes to",
    )
    parser.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the emulator until SIGINT/SIGTERM; returns the process exit code (2: bad
    options or the address cannot be bound)."""
    args = build_parser().parse_args(argv)
    level = logging.getLevelName(args.log_level.upper())
    if not isinstance(level, int):
        _log.error("--log-level must be DEBUG, INFO, WARNING or ERROR, got %r", args.log_level)
        return 2
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        config = EmulatorConfig(
            host=args.host,
            polyscope_version=args.polyscope_version,
            twin=TwinParams(seed=args.seed),
            capture_dir=args.capture_dir,
        )
        emulator = UREmulator(config)
        emulator.start()
    except (InvalidInput, OSError) as exc:
        _log.error("cannot start the UR emulator on %s: %s", args.host, exc)
        return 2

    def _stop(_signum: int, _frame: FrameType | None) -> None:
        emulator.stop()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    emulator.serve()
    return 0


if __name__ == "__main__":
    sys.exit(main())
