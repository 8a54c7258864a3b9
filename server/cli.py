"""The ``coilpilot`` command line.

Subcommands:
    demo        run the control core end to end on the synthetic bench (``server.demo``) and
                print the figures (``--json`` for machine-readable output).
    experiment  ``paper``: the paper's E1-E5 on the twin (sim.paper) into a directory
                (results.json, report.md, plots); ``run SCENARIO.toml``: one run from a
                scenario file (docs/scenarios.md) into a directory (metrics.json, plots).
    serve       the console server (FastAPI, the controller worker; server.app).
    user        ``add NAME --role ROLE``: a console user (password from stdin).
    bench       ``twin``: the twin's speed with the controller in the loop; ``loop``: the
                controller worker's 500 Hz timing on the twin; both as JSON.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench import loop, record, twin
from bench.report import emit
from control.errors import CoilPilotError
from server import audit_cli
from server.demo import DemoConfig, format_report, run_demo
from sim import experiments, paper, plots, scenario
from sim.ur_emulator.__main__ import build_parser as emulator_parser
from sim.ur_emulator.__main__ import main as emulator_main


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="coilpilot", description="CoilPilot: operator console for robotized TMS."
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    demo = commands.add_parser(
        "demo",
        help="run the control core end to end on the synthetic bench",
        description="Calibrate, register, plan and compute the first force command on a "
        "synthetic bench with Polaris-like noise; print every figure.",
    )
    demo.add_argument("--seed", type=_positive_int, default=7, help="random seed (default 7)")
    demo.add_argument("--json", action="store_true", help="print the report as JSON")

    experiment = commands.add_parser(
        "experiment", help="run experiments on the digital twin", description=None
    )
    which = experiment.add_subparsers(dest="experiment", required=True, metavar="KIND")
    paper = which.add_parser(
        "paper",
        help="the paper's experiments E1-E5",
        description="Calibrate and register through the twin, approach F3, then run E1-E5 "
        "of SPEC §7; write results.json, report.md and the plots into --out.",
    )
    paper.add_argument("--out", type=Path, required=True, help="output directory")
    paper.add_argument("--quick", action="store_true", help="shorter runs (12 s, E5 22 s)")
    paper.add_argument("--seed", type=_positive_int, default=0, help="random seed (default 0)")
    paper.add_argument(
        "--command-latency",
        type=int,
        choices=(0, 1),
        default=0,
        help="periods the twin applies each speedL/servoL/forceMode late: 0 (default, the "
        "twin as identified) or 1 (the UR's RTDE timing)",
    )
    one = which.add_parser(
        "run",
        help="one run from a scenario file",
        description="Run one scenario (format: docs/scenarios.md); write metrics.json and "
        "plots into --out.",
    )
    one.add_argument("scenario", type=Path, help="scenario TOML file")
    one.add_argument("--out", type=Path, required=True, help="output directory")
    one.add_argument(
        "--via-rtde",
        action="store_true",
        help="drive the robot through ur_rtde (URRobot) and the tracker through OpenIGTLink "
        "against a UR emulator process, in real time (docs/ur-emulator.md)",
    )

    serve = commands.add_parser(
        "serve",
        help="start the console (FastAPI + the controller worker)",
        description="Start the console server. With no options it runs on the MuJoCo twin "
        "(--robot ur-emulator: the twin behind the UR controller emulator, through ur_rtde), keeps "
        "an SQLite database in the data directory and listens on 127.0.0.1:8000. Every "
        "option can also come from the environment (COILPILOT_HOST, COILPILOT_PORT, ...).",
    )
    serve.add_argument("--host", default=None, help="listen address (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=None, help="listen port (default 8000)")
    serve.add_argument("--data-dir", type=Path, default=None, help="data directory")
    serve.add_argument("--database-url", default=None, help="SQLAlchemy URL (default SQLite)")
    serve.add_argument(
        "--robot",
        default=None,
        help="auto (default: ur-emulator where the kernel can hold the 2 ms loop through "
        "ur_rtde, else twin; the log says which and why), twin (the twin in the worker), "
        "ur-emulator (the twin behind the UR emulator through ur_rtde; ur-emulator:127.x.y.z "
        "for another loopback address) or ur:HOST",
    )
    serve.add_argument(
        "--tracker", default=None, help="twin (default), openigtlink:HOST:PORT or ndi:HOST"
    )

    commands.add_parser(
        "ur-emulator",
        parents=[emulator_parser()],
        add_help=False,
        help="a standalone UR controller emulator (the twin behind it) for any ur_rtde program",
        description="Serve the UR dashboard (29999), script (30003) and RTDE (30004) ports and "
        "the twin's tracker over OpenIGTLink (18944) on a loopback address until interrupted "
        "(docs/ur-emulator.md).",
    )

    audit_cli.add_parser(commands)

    user = commands.add_parser("user", help="manage console users")
    user_commands = user.add_subparsers(dest="user_command", required=True, metavar="ACTION")
    add = user_commands.add_parser(
        "add",
        help="add a user (the password is read from stdin)",
        description="Add a user to the console's database (COILPILOT_DATABASE_URL or the data "
        "directory's SQLite file, migrated first). The password comes from stdin, at least 12 "
        "characters.",
    )
    add.add_argument("name", help="login name (letters, digits, '-', '_')")
    add.add_argument(
        "--role", required=True, choices=["admin", "operator", "reviewer", "integration"]
    )
    add.add_argument("--data-dir", type=Path, default=None, help="data directory")
    add.add_argument("--database-url", default=None, help="SQLAlchemy URL (default SQLite)")

    bench = commands.add_parser("bench", help="benchmarks (JSON figures)")
    target = bench.add_subparsers(dest="bench", required=True, metavar="WHAT")
    twin = target.add_parser(
        "twin",
        help="twin speed with the controller in the loop",
        description="Real-time factor of the standard twin scene in force control (1 ms "
        "physics, 2 ms control, the Python controller in the loop), and the wall time of "
        "`experiment paper` at full durations.",
    )
    twin.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    twin.add_argument(
        "--no-paper", action="store_true", help="skip timing `experiment paper` (~2 min)"
    )
    loop_bench = target.add_parser(
        "loop",
        help="the controller worker's 500 Hz timing with the twin in the loop",
        description="Run the worker process on the twin paced to the wall clock through a "
        "full session into force control; report rate, period, compute percentiles, late "
        "cycles, CPU and tracker-to-command latency (bench/loop.py), and the same lateness "
        "count for a trivial loop on this machine.",
    )
    loop_bench.add_argument("--seconds", type=_seconds, default=30.0, help="wall time [s]")
    loop_bench.add_argument(
        "--baseline-s", type=float, default=10.0, help="trivial-loop baseline [s] (0: none)"
    )
    loop_bench.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    record_bench = target.add_parser(
        "record",
        help="the recorder: every 500 Hz sample of a session into the database",
        description="Run the worker on the paced twin through a full session while the "
        "recorder stores it in a fresh SQLite file; report samples expected, stored and lost, "
        "the database size per 30 minutes and the overview time (bench/record.py).",
    )
    record_bench.add_argument("--seconds", type=_seconds, default=60.0, help="wall time [s]")
    record_bench.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    stream_bench = target.add_parser(
        "stream",
        help="the live stream: N websocket clients on a real console in contact",
        description="Start a real console (uvicorn, worker on the paced twin) in a temporary "
        "data directory, drive a session into contact over REST, connect N clients to "
        "/ws/live and report per-client rate, sample-to-receipt latency and the worker's late "
        "cycles during the run (bench/stream.py).",
    )
    stream_bench.add_argument("--clients", type=int, default=10, help="websocket clients")
    stream_bench.add_argument("--seconds", type=_seconds, default=30.0, help="streaming [s]")
    stream_bench.add_argument(
        "--live-rate-hz", type=float, default=30.0, help="the server's live rate [Hz], 1-60"
    )
    stream_bench.add_argument(
        "--baseline-s", type=float, default=10.0, help="in contact with no client first [s]"
    )
    stream_bench.add_argument(
        "--rest-rps", type=float, default=0.0, help="REST GETs per second alongside (0: none)"
    )
    stream_bench.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    review_bench = target.add_parser(
        "review",
        help="how fast a long recorded session opens in the browser's review page",
        description="Build a synthetic recorded session of --minutes in a temporary database, "
        "start the real console on it and open its review page in Debian's chromium --opens "
        "times: time to the overview plots drawn, and the overview and report requests "
        "(bench/review.py).",
    )
    review_bench.add_argument("--minutes", type=float, default=30.0, help="session length")
    review_bench.add_argument("--opens", type=int, default=5, help="times the page is opened")
    review_bench.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    faults_bench = target.add_parser(
        "faults",
        help="the fault-injection suite: DIR/faults.json and DIR/faults.md",
        description="Inject each fault into a worker session in contact on the paced twin and "
        "measure the reaction, the time to the safe state, the highest contact force and the "
        "telemetry lost (bench/faults.py; docs/safety.md).",
    )
    faults_bench.add_argument("--out", type=Path, required=True, help="output directory")
    faults_bench.add_argument(
        "--only", nargs="*", default=None, metavar="FAULT", help="run only these faults (names)"
    )
    rtde_bench = target.add_parser(
        "rtde",
        help="the ur_rtde path at 500 Hz against the UR emulator: cycle period, call latency",
        description="Start a UR emulator, connect URRobot (ur_rtde), press the coil on the "
        "head in force mode at 500 Hz, then speedL; report cycle period and per-call latency "
        "p50/p99/max (bench/rtde.py).",
    )
    rtde_bench.add_argument("--seconds", type=float, default=10.0, help="force mode [s]")
    rtde_bench.add_argument("--speed-s", type=float, default=1.0, help="speedL phase [s]")
    rtde_bench.add_argument("--host", default="127.0.0.11", help="the emulator's address")
    rtde_bench.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    compare_bench = target.add_parser(
        "compare-rtde",
        help="a scenario (default E3) on the direct twin and through ur_rtde, compared",
        description="Run the scenario on the lock-step twin, then through URRobot (ur_rtde) "
        "against a UR emulator up to ATTEMPTS times; report how each attempt ended, the "
        "difference of e and F_c over the force control both ran, and for a completed "
        "attempt each figure against the stated tolerance (bench/compare_rtde.py).",
    )
    compare_bench.add_argument(
        "scenario", type=Path, nargs="?", default=None, help="scenario file (default: E3)"
    )
    compare_bench.add_argument("--attempts", type=int, default=3, help="runs through ur_rtde")
    compare_bench.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    return parser


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of seconds, got {text!r}") from None
    if not 2.0 <= value <= 3600.0:
        raise argparse.ArgumentTypeError(f"must be in [2, 3600] s, got {value:g}")
    return value


def _fail(command: str, exc: Exception) -> int:
    print(f"coilpilot {command}: {exc}", file=sys.stderr)
    return 1


def _experiment(args: argparse.Namespace) -> int:
    if args.experiment == "paper":
        paper_config = paper.PaperConfig.of(
            quick=args.quick, seed=args.seed, command_latency_periods=args.command_latency
        )
        try:
            result = paper.run_paper(paper_config, progress=lambda m: print(f"  {m}", flush=True))
            written = paper.write_outputs(result, args.out)
        except (CoilPilotError, OSError) as exc:
            return _fail("experiment paper", exc)
        for row in result.results["statements"]:
            verdict = {True: "holds", False: "does not hold", None: "not assessed"}[row["holds"]]
            print(f"{row['experiment']}: {row['statement']}: {row['measured']} -> {verdict}")
        print(
            f"wall time {result.results['meta']['wall_s']} s; wrote "
            + ", ".join(p.name for p in written)
            + f" in {args.out}"
        )
        return 0
    try:
        config = scenario.load_scenario(args.scenario)
        extra: dict[str, Any] = {}
        if args.via_rtde:
            from sim.ur_emulator import rig  # noqa: PLC0415 (ur_rtde, pyigtl only when asked)

            through = rig.run_via_rtde(config)
            record = through.record
            extra = {"via": "rtde", "emulator_slips": through.slips, "loop": through.scheduling}
        else:
            record = experiments.run(config)
        figures: dict[str, Any] = experiments.metrics(record, config.controller.period_s)
        figures.update(extra)
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "metrics.json").write_text(json.dumps(figures, indent=2) + "\n")
        plots.run_figures(record, args.out, args.scenario.stem)
    except (CoilPilotError, OSError) as exc:
        return _fail("experiment run", exc)
    print(json.dumps(figures, indent=2))
    return 0


def _bench(args: argparse.Namespace) -> int:
    if args.bench == "rtde":
        from bench import rtde  # noqa: PLC0415 (ur_rtde only when asked)

        try:
            figures_rtde = rtde.measure(args.seconds, speed_s=args.speed_s, host=args.host)
        except CoilPilotError as exc:
            return _fail("bench rtde", exc)
        emit(figures_rtde, args.out)
        return 0
    if args.bench == "review":
        from bench import review  # noqa: PLC0415 (Playwright only when asked)

        argv = ["--minutes", str(args.minutes), "--opens", str(args.opens)]
        review.main([*argv, *(["--out", str(args.out)] if args.out else [])])
        return 0
    if args.bench == "compare-rtde":
        from bench import compare_rtde  # noqa: PLC0415 (ur_rtde only when asked)

        try:
            path = args.scenario or compare_rtde.DEFAULT_SCENARIO
            emit(compare_rtde.measure(path, args.attempts), args.out)
        except CoilPilotError as exc:
            return _fail("bench compare-rtde", exc)
        return 0
    if args.bench == "faults":
        from bench import faults  # noqa: PLC0415

        try:
            emit(faults.run(args.out, args.only), None)
        except CoilPilotError as exc:
            return _fail("bench faults", exc)
        return 0
    if args.bench == "stream":
        from bench import stream  # noqa: PLC0415 (needs httpx and websockets clients)

        try:
            figures_stream = stream.run(
                args.clients,
                args.seconds,
                live_rate_hz=args.live_rate_hz,
                baseline_s=args.baseline_s,
                rest_rps=args.rest_rps,
            )
        except CoilPilotError as exc:
            return _fail("bench stream", exc)
        emit(figures_stream, args.out)
        return 0
    if args.bench == "record":
        try:
            emit(record.measure(args.seconds), args.out)
        except CoilPilotError as exc:
            return _fail("bench record", exc)
        return 0
    if args.bench == "loop":
        if not 0.0 <= args.baseline_s <= 600.0:
            return _fail("bench loop", ValueError("--baseline-s must be in [0, 600]"))
        try:
            figures_loop = loop.measure(args.seconds)
        except CoilPilotError as exc:
            return _fail("bench loop", exc)
        if args.baseline_s > 0.0:
            figures_loop["baseline"] = loop.baseline(args.baseline_s)
        emit(figures_loop, args.out)
        return 0
    figures: dict[str, Any] = twin.measure_both(contact_s=3.0)
    in_process, pipelined = figures["in_process"], figures["pipelined"]
    report = {
        "rtf": pipelined["rtf_contact"],
        "rtf_of": "the pipelined twin (sim.pipelined; one period of command latency, as on "
        "the UR); rtf_in_process is the in-process twin the experiments use",
        "rtf_in_process": in_process["rtf_contact"],
        "step_us_p50": in_process["twin_us_p50"],
        "controller_us_p50": in_process["controller_us_p50"],
        **figures,
        "paper_wall_s": None,
    }
    if not args.no_paper:
        started = time.perf_counter()
        paper.run_paper(paper.PaperConfig.of(quick=False, seed=0))
        report["paper_wall_s"] = round(time.perf_counter() - started, 1)
    emit(report, args.out)
    return 0


def _serve(args: argparse.Namespace) -> int:
    import uvicorn  # noqa: PLC0415 (only the server needs it)

    from server.app import create_app  # noqa: PLC0415
    from server.settings import load_settings  # noqa: PLC0415

    try:
        settings = load_settings(
            host=args.host,
            port=args.port,
            data_dir=args.data_dir,
            database_url=args.database_url,
            robot=args.robot,
            tracker=args.tracker,
        )
    except CoilPilotError as exc:
        return _fail("serve", exc)
    print(
        f"CoilPilot on http://{settings.host}:{settings.port}/ (robot {settings.robot}, "
        f"tracker {settings.tracker}, data {settings.resolved_data_dir}); Ctrl-C stops it. "
        "First start: log in as 'admin' with COILPILOT_ADMIN_PASSWORD, or with the password "
        "printed once below; add users on the Admin page or with `coilpilot user add`.",
        flush=True,
    )
    config = uvicorn.Config(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level="info",
        # The client address and scheme come from X-Forwarded-* only when the peer is a
        # trusted reverse proxy (login throttling per address, the view cookie's Secure).
        proxy_headers=True,
        forwarded_allow_ips=settings.trusted_proxies,
    )
    with contextlib.suppress(KeyboardInterrupt):  # uvicorn re-raises Ctrl-C after shutdown
        uvicorn.Server(config).run()
    return 0


def _user(args: argparse.Namespace) -> int:
    from server.auth import add_user  # noqa: PLC0415
    from server.db.engine import make_engine, migrate  # noqa: PLC0415
    from server.settings import load_settings  # noqa: PLC0415

    try:
        settings = load_settings(data_dir=args.data_dir, database_url=args.database_url)
        password = sys.stdin.readline().rstrip("\n")
        settings.resolved_data_dir.mkdir(parents=True, exist_ok=True)
        url = settings.resolved_database_url
        migrate(url)
        engine = make_engine(url)
        try:
            created = add_user(engine, args.name, args.role, password)
        finally:
            engine.dispose()
    except CoilPilotError as exc:
        return _fail("user add", exc)
    print(f"user {created.name!r} ({created.role}) added")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``coilpilot`` console script; returns the process exit code."""
    given = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(given)
    if args.command == "ur-emulator":
        return emulator_main(given[given.index("ur-emulator") + 1 :])
    if args.command == "demo":
        try:
            report = run_demo(DemoConfig(seed=args.seed))
        except CoilPilotError as exc:
            print(f"coilpilot demo: {exc}", file=sys.stderr)
            return 1
        print(json.dumps(report, indent=2) if args.json else format_report(report))
        return 0 if "stopped" not in report else 1
    if args.command == "experiment":
        return _experiment(args)
    if args.command == "bench":
        return _bench(args)
    if args.command == "serve":
        return _serve(args)
    if args.command == "user":
        return _user(args)
    if args.command == "audit":
        return audit_cli.run(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
