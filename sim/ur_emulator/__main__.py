"""``python -m sim.ur_emulator``: a standalone emulated UR controller with the twin behind it.

Serves the dashboard (29999), script (30003) and RTDE (30004) ports and the twin's tracker
over OpenIGTLink (``--igtl-port``, 18944) on ``--host`` until interrupted (SIGINT or
SIGTERM); any ur_rtde 1.6.5 program and any OpenIGTLink client can connect to it.

``--twin-pickle FILE`` loads the full :class:`~sim.twin.TwinParams` from a pickle written by
:class:`sim.ur_emulator.process.EmulatorProcess` (trusted input: load only a file your own
process wrote; unpickling runs code). Without it the twin is the default one with ``--seed``.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import pickle
import signal
import sys
import threading
import time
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
    parser.add_argument(
        "--seed", type=int, default=None, help="twin seed (F/T and tracker errors; default 0)"
    )
    parser.add_argument(
        "--twin-pickle",
        type=Path,
        default=None,
        help="pickled TwinParams written by EmulatorProcess (trusted file only); --seed "
        "replaces its seed when given",
    )
    parser.add_argument(
        "--igtl-port",
        type=int,
        default=18944,
        help="OpenIGTLink port of the twin's tracker (default %(default)s; 0: none)",
    )
    parser.add_argument(
        "--publish-truth",
        action="store_true",
        help="also send the twin's true marker poses (simulator-only OpenIGTLink devices)",
    )
    parser.add_argument(
        "--capture-dir",
        type=Path,
        default=None,
        help="directory to write the received program and the RTDE recipes to",
    )
    parser.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    parser.add_argument(
        "--parent-pid",
        type=int,
        default=None,
        help="exit when this process is gone (checked every 0.5 s; EmulatorProcess sets it)",
    )
    return parser


PARENT_CHECK_S = 0.5
"""How often the emulator checks that ``--parent-pid`` still lives [s]."""


def _watch_parent(pid: int, emulator: UREmulator) -> None:
    """Stop ``emulator`` once process ``pid`` is gone (this process is re-parented)."""

    def watch() -> None:
        while os.getppid() == pid:
            time.sleep(PARENT_CHECK_S)
        _log.warning("parent process %d is gone: stopping the emulator", pid)
        emulator.stop()

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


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
        twin = _twin_params(args.twin_pickle, args.seed)
        config = EmulatorConfig(
            host=args.host,
            polyscope_version=args.polyscope_version,
            twin=twin,
            capture_dir=args.capture_dir,
            igtl_port=args.igtl_port or None,
            publish_truth=args.publish_truth,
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
    if args.parent_pid is not None:
        _watch_parent(args.parent_pid, emulator)
    emulator.serve()
    return 0


def _twin_params(path: Path | None, seed: int | None) -> TwinParams:
    """The twin's parameters: from the pickle (``seed`` replacing its seed unless None), or
    the default twin with ``seed`` (default 0).

    Raises:
        InvalidInput: the file cannot be read or holds no TwinParams.
    """
    if path is None:
        return TwinParams(seed=0 if seed is None else seed)
    try:
        with path.open("rb") as source:
            params = pickle.load(source)
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError) as exc:
        raise InvalidInput(f"--twin-pickle {path}: cannot load TwinParams: {exc}") from exc
    if not isinstance(params, TwinParams):
        raise InvalidInput(
            f"--twin-pickle {path} must hold a TwinParams, got {type(params).__name__}"
        )
    return params if seed is None else dataclasses.replace(params, seed=seed)


if __name__ == "__main__":
    sys.exit(main())
