"""The emulator process: dashboard (29999), script (30003) and RTDE (30004) on one address.

:class:`UREmulator` fronts a :class:`sim.twin.Twin` (paced to the wall clock) with the three
servers ur_rtde 1.6.5 connects to. Threads: one accepting thread per port and one thread per
connection do the I/O; the **control loop** (:meth:`UREmulator.serve`, the calling thread)
is the only one that touches the twin. Per 2 ms period it applies queued dashboard actions
and script uploads, runs one cycle of the uploaded program's command state machine
(:mod:`sim.ur_emulator.script`) on the latest RTDE inputs, and advances the twin one period;
after every period (also inside blocking commands, through a physics listener) it publishes
a snapshot of the RTDE outputs, which each RTDE connection's sender thread streams at the
frequency its recipe asked for.

Run it as its own process (``python -m sim.ur_emulator --host 127.0.0.2``): ur_rtde's
constructors hold the GIL while connecting, so an emulator in the client's process deadlocks.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import functools
import logging
import select
import socket
import struct
import threading
import time
from collections.abc import Callable
from concurrent import futures
from dataclasses import dataclass, field
from pathlib import Path

import mujoco

from control import frames
from control.errors import InvalidInput
from control.robot.protocol import RuntimeState, SafetyMode
from sim.twin import Twin, TwinParams
from sim.ur_emulator import dashboard, extensions, igtl, rtde
from sim.ur_emulator.extensions import Extension, ExtensionKind
from sim.ur_emulator.script import ScriptMachine, parse_program

_log = logging.getLogger(__name__)

DASHBOARD_PORT, SCRIPT_PORT, RTDE_PORT = 29999, 30003, 30004
"""The controller's fixed ports (UR-RTDE.md)."""
MAX_FREQUENCY_HZ = 500.0
"""e-Series RTDE output rate [Hz]; one output sample per control period."""
MAX_LAG_S = 0.1
"""[s] a twin behind the wall clock by up to this runs periods back to back to catch up; by
more, its clock is re-anchored (a slip, logged). A loaded machine (other processes on the
cores) delays single periods; catching up keeps the average rate at 500 Hz."""
DASHBOARD_ACTION_WAIT_S = 2.0
"""[s] how long a dashboard command with an effect (stop, play, power, unlock) waits for the
control loop to apply it before the reply goes out anyway (a stalled loop)."""
EXTENSION_TIMEOUT_S = 10.0
"""[s] how long a ``coilpilot ...`` dashboard command waits for the control loop (which runs
queued actions between commands: a blocking move finishes first)."""


@dataclass(frozen=True)
class EmulatorConfig:
    """How the emulator is set up.

    Attributes:
        host: loopback address to serve on (one emulator per address: the ports are fixed).
        polyscope_version: reported PolyScope version ``major.minor.bugfix.build``; ur_rtde
            adapts its script to it. Default 5.11.1.108318.
        serial_number: the dashboard's ``get serial number``.
        twin: the twin behind the controller (``paced`` is ignored: the emulator paces it).
        capture_dir: an existing directory where the emulator writes the last program
            received on the script port (``program.script``) and appends every RTDE recipe
            requested (``recipes.txt``, lines ``outputs <names>`` / ``inputs <names>``): the
            conformance test reads what ur_rtde sends. None: nothing written.
        igtl_port: TCP port of the OpenIGTLink server streaming the twin's tracker frames
            (:mod:`sim.ur_emulator.igtl`), default 18944; None: no OpenIGTLink server.
        publish_truth: also send the twin's true marker poses as the simulator-only
            OpenIGTLink devices ``igtl.TRUTH_DEVICES`` (experiments' ground truth).
    """

    host: str = "127.0.0.2"
    polyscope_version: str = "5.11.1.108318"
    serial_number: str = "20235500001"
    twin: TwinParams = field(default_factory=TwinParams)
    capture_dir: Path | None = None
    igtl_port: int | None = igtl.IGTL_PORT
    publish_truth: bool = False

    def __post_init__(self) -> None:
        try:
            socket.inet_aton(self.host)
        except OSError:
            raise InvalidInput(
                f"EmulatorConfig.host must be an IPv4 address, got {self.host!r}"
            ) from None
        parts = self.polyscope_version.split(".")
        if len(parts) != 4 or not all(p.isdigit() for p in parts):
            raise InvalidInput(
                "EmulatorConfig.polyscope_version must be major.minor.bugfix.build "
                f"(e.g. 5.11.1.108318), got {self.polyscope_version!r}"
            )
        port = self.igtl_port
        if port is not None and (
            isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535
        ):
            raise InvalidInput(
                f"EmulatorConfig.igtl_port must be an int in [1, 65535] or None, got {port!r}"
            )
        if port in (DASHBOARD_PORT, SCRIPT_PORT, RTDE_PORT):
            raise InvalidInput(
                f"EmulatorConfig.igtl_port {port} is one of the UR ports (29999, 30003, 30004)"
            )

    @property
    def version(self) -> tuple[int, int, int, int]:
        """The PolyScope version as four integers."""
        a, b, c, d = (int(p) for p in self.polyscope_version.split("."))
        return a, b, c, d


class RobotMode(enum.IntEnum):
    """RTDE ``robot_mode`` values the emulator reports (UR's numbering)."""

    POWER_OFF = 3
    IDLE = 5
    RUNNING = 7


class _Shared:
    """State the I/O threads and the control loop exchange, under one lock."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.published = threading.Condition(self.lock)
        self.inputs: dict[str, object] = {}
        self.input_owner: dict[str, int] = {}
        self.updates: dict[str, int] = {}
        self.outputs: dict[str, object] = {}
        self.sequence = 0
        self.actions: list[Callable[[], None]] = []
        self.rtde_sockets: set[socket.socket] = set()
        self.dashboard_view: dashboard.DashboardView | None = None


class UREmulator:
    """The emulated controller on ``config.host`` (module docstring).

    Args:
        config: the emulator's setup.
        twin: a twin to front (tests), built unpaced (``paced=False``: the emulator paces
            it); by default one is built from ``config.twin``.

    Raises:
        InvalidInput: ``twin`` is paced (it would re-anchor its clock at every late period and
            fall behind the wall clock on a loaded machine).
    """

    def __init__(self, config: EmulatorConfig, twin: Twin | None = None) -> None:
        self._config = config
        if twin is None:
            twin = Twin(dataclasses.replace(config.twin, paced=False))
        if twin.params.paced:
            raise InvalidInput("UREmulator paces the twin itself: build it with paced=False")
        self._twin = twin
        self._robot = twin.robot
        self._shared = _Shared()
        self._stop = threading.Event()
        self._sockets: set[socket.socket] = set()
        self._sockets_lock = threading.Lock()
        self._capture_lock = threading.Lock()
        self._machine: ScriptMachine | None = None
        self._program_text = ""
        self._program_running = False
        self._robot_mode = RobotMode.RUNNING
        self._steps = 0
        self._steps_per_period = round(
            self._robot.params.control_period_s / float(twin.model.opt.timestep)
        )
        self._t0 = time.monotonic()
        self._wall_anchor: float | None = None
        self._t_protective: float | None = None
        self._unlock_delay_s = self._robot.params.protective_stop_unlock_delay_s
        self._slips = 0
        self._conn_ids = iter(range(1, 1 << 30))
        self._payload_kg = float(twin.model.body_mass[twin.handles.coil_body])
        self._emergency_stop = False
        self._igtl = (
            None
            if config.igtl_port is None
            else igtl.TrackerStreamer(config.host, config.igtl_port)
        )
        self._igtl_epoch_s = time.time() - float(twin.data.time)
        self._last_frame_number: int | None = None
        self._robot.add_physics_listener(self._on_physics_step)
        self._publish()

    @property
    def twin(self) -> Twin:
        """The twin behind the controller."""
        return self._twin

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Bind the three ports (and the OpenIGTLink port) and start the accepting threads.

        Raises:
            OSError: a port is in use or the address cannot be bound (call :meth:`stop` to
                close the ports already bound).
        """
        servers = []
        for port, handler in (
            (DASHBOARD_PORT, self._serve_dashboard),
            (SCRIPT_PORT, self._serve_script),
            (RTDE_PORT, self._serve_rtde),
        ):
            server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._track(server)
            server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            server.bind((self._config.host, port))
            server.listen(8)
            servers.append((server, handler))
        if self._igtl is not None:
            self._igtl.start()
        # All listen before any is served: a client that reached one finds the others.
        for server, handler in servers:
            self._spawn(self._accept, server, handler)
        _log.info(
            "UR emulator serving on %s (29999, 30003, 30004; OpenIGTLink %s)",
            self._config.host,
            "off" if self._config.igtl_port is None else self._config.igtl_port,
        )

    def stop(self) -> None:
        """Ask :meth:`serve` to return and close every socket."""
        self._stop.set()
        with self._shared.lock:
            self._shared.published.notify_all()
        if self._igtl is not None:
            self._igtl.stop()
        with self._sockets_lock:
            sockets = list(self._sockets)
        for sock in sockets:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                sock.close()

    def serve(self) -> None:
        """Run the control loop until :meth:`stop` (module docstring); closes the twin."""
        robot = self._robot
        try:
            while not self._stop.is_set():
                self._run_actions()
                self._cycle()
                robot.wait_period(robot.init_period())
        finally:
            self.stop()
            robot.close()

    # ------------------------------------------------------------------ the control loop

    def _rtde_input_waiting(self) -> bool:
        """Whether an RTDE connection has received bytes its reader has not read yet."""
        with self._shared.lock:
            sockets = list(self._shared.rtde_sockets)
        try:
            readable, _, _ = select.select(sockets, [], [], 0.0)
        except (OSError, ValueError):  # a socket closed meanwhile
            return False
        return bool(readable)

    def _cycle(self) -> None:
        """One cycle of the running program on the latest inputs."""
        machine = self._machine
        if machine is None or not self._program_running:
            return
        with self._shared.lock:
            inputs = dict(self._shared.inputs)
            updates = dict(self._shared.updates)
        machine.step(inputs, updates, self._rtde_input_waiting)
        if not machine.running:
            self._program_running = False
            self._publish()

    def _run_actions(self) -> None:
        with self._shared.lock:
            actions, self._shared.actions = self._shared.actions, []
        for action in actions:
            action()

    def _queue(self, action: Callable[[], None]) -> None:
        with self._shared.lock:
            self._shared.actions.append(action)

    def _on_physics_step(self, t: float, _data: mujoco.MjData) -> None:
        self._steps += 1
        if self._steps % self._steps_per_period == 0:
            self._publish()
            self._stream_tracker()
            self._pace(t)

    def _stream_tracker(self) -> None:
        """Send a tracker frame the twin delivered since the last period (OpenIGTLink)."""
        if self._igtl is None:
            return
        frame = self._twin.tracker.latest_frame()
        if frame is None or frame.frame_number == self._last_frame_number:
            return
        self._last_frame_number = frame.frame_number
        stamp = self._igtl_epoch_s + frame.t_tracker_s
        messages = igtl.transform_messages(frame, stamp)
        if self._config.publish_truth:
            twin = self._twin
            truth = {
                "coil": twin.T_cam_base @ twin.T_base_flange() @ twin.params.T_flange_marker,
                "head": twin.T_cam_base @ twin.T_base_head() @ twin.params.T_head_marker,
            }
            messages += igtl.truth_messages(truth, stamp)
        self._igtl.publish(messages)

    def _pace(self, sim_s: float) -> None:
        """Hold twin time to the wall clock (also inside blocking commands): sleep until the
        period's wall deadline; behind by up to :data:`MAX_LAG_S`, run on without sleeping
        (catch up); further behind, re-anchor the clock and log it."""
        now = time.monotonic()
        if self._wall_anchor is None:
            self._wall_anchor = now - sim_s
            return
        deadline = self._wall_anchor + sim_s
        if now > deadline + MAX_LAG_S:
            self._slips += 1
            _log.warning(
                "the twin fell %.0f ms behind the wall clock (slip %d): re-anchored",
                1e3 * (now - deadline),
                self._slips,
            )
            self._wall_anchor = now - sim_s
        elif deadline > now:
            time.sleep(deadline - now)

    def _publish(self) -> None:
        """Snapshot the RTDE outputs and wake the senders."""
        robot, status = self._robot, self._robot.status()
        machine = self._machine
        running = (
            self._program_running
            and machine is not None
            and machine.running
            and status.runtime_state is RuntimeState.PLAYING
        )
        safety = SafetyMode.ROBOT_EMERGENCY_STOP if self._emergency_stop else status.safety_mode
        pose, speed = robot.tcp_pose().tolist(), robot.tcp_speed().tolist()
        q = robot.joint_positions().tolist()
        outputs: dict[str, object] = {
            "timestamp": time.monotonic() - self._t0,
            "actual_TCP_pose": pose,
            "target_TCP_pose": pose,
            "actual_TCP_speed": speed,
            "target_TCP_speed": speed,
            "actual_TCP_force": robot.tcp_force().tolist(),
            "actual_q": q,
            "target_q": q,
            "actual_qd": self._twin.data.qvel[self._twin.handles.arm_qvel].tolist(),
            "robot_mode": int(self._robot_mode),
            "joint_mode": (253,) * 6,
            "safety_mode": int(safety),
            "safety_status": int(safety),
            "safety_status_bits": safety_status_bits(safety),
            "runtime_state": int(RuntimeState.PLAYING if running else RuntimeState.STOPPED),
            "robot_status_bits": (0 if self._robot_mode is RobotMode.POWER_OFF else 1)
            | (2 if running else 0),
            "speed_scaling": 1.0,
            "target_speed_fraction": 1.0,
            "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0,
            "joint_temperatures": (30.0,) * 6,
            "payload": self._payload_kg,
        }
        if machine is not None:
            outputs.update(machine.outputs())
        now = float(self._twin.data.time)
        if safety is not SafetyMode.PROTECTIVE_STOP:
            self._t_protective = None
        elif self._t_protective is None:
            self._t_protective = now
        unlock_wait = (
            0.0
            if self._t_protective is None
            else max(0.0, self._unlock_delay_s - (now - self._t_protective))
        )
        view = dashboard.DashboardView(
            polyscope_version=self._config.polyscope_version,
            serial_number=self._config.serial_number,
            robot_mode=self._robot_mode.name,
            safety_mode=safety.name,
            program_running=running,
            program_loaded=bool(self._program_text),
            unlock_wait_s=unlock_wait,
        )
        with self._shared.lock:
            self._shared.outputs = outputs
            self._shared.dashboard_view = view
            self._shared.sequence += 1
            self._shared.published.notify_all()

    # ---- actions run on the control loop

    def _load_program(self, text: str) -> None:
        """A program arrived on the script port: it replaces the running one."""
        if self._config.capture_dir is not None:
            (self._config.capture_dir / "program.script").write_text(text, encoding="utf-8")
        if self._robot_mode is not RobotMode.RUNNING:
            _log.warning("program not started: the robot is not RUNNING (power on, brake release)")
            return
        try:
            program = parse_program(text)
        except InvalidInput as exc:
            _log.warning("program refused: %s", exc)
            return
        if self._machine is not None and self._program_running:
            self._machine.abort("replaced by a new program")
        if not self._robot.reupload_script():
            _log.warning("program not started: %s", self._robot.last_error)
            self._program_running = False
            self._publish()
            return
        self._program_text = text
        with self._shared.lock:
            self._shared.inputs = {
                k: v for k, v in self._shared.inputs.items() if not k.startswith("input_int")
            }
        scene = self._twin.params.scene
        self._machine = ScriptMachine(
            self._robot,
            program,
            tcp_offset=frames.matrix_to_ur_pose(scene.coil.T_flange_tool),
            payload_kg=self._payload_kg,
            ur5e=scene.ur5e,
            watchdog_clock=time.monotonic,
        )
        self._program_running = True
        _log.info("program %s started (register offset %d)", program.name, program.offset)
        self._publish()

    def _stop_program(self, reason: str) -> None:
        if self._machine is not None and self._program_running:
            self._machine.abort(reason)
        self._program_running = False
        self._publish()

    def _dashboard_action_then(
        self, action: dashboard.DashboardAction, done: threading.Event
    ) -> None:
        try:
            self._dashboard_action(action)
        finally:
            done.set()

    def _dashboard_action(self, action: dashboard.DashboardAction) -> None:
        actions = dashboard.DashboardAction
        if action in (actions.STOP, actions.PAUSE):
            self._stop_program(f"dashboard {action.value}")
        elif action is actions.PLAY and self._program_text:
            self._load_program(self._program_text)
        elif action is actions.POWER_OFF:
            self._stop_program("dashboard power off")
            self._robot_mode = RobotMode.POWER_OFF
        elif action in (actions.POWER_ON, actions.BRAKE_RELEASE) and self._emergency_stop:
            _log.warning("dashboard %s ignored: the emergency stop is pressed", action.value)
        elif action is actions.POWER_ON and self._robot_mode is RobotMode.POWER_OFF:
            self._robot_mode = RobotMode.IDLE
        elif action is actions.BRAKE_RELEASE and self._robot_mode is RobotMode.IDLE:
            self._robot_mode = RobotMode.RUNNING
        elif action is actions.UNLOCK_PROTECTIVE_STOP and not self._robot.unlock_protective_stop():
            _log.warning("%s", self._robot.last_error)
        self._publish()

    def _extension(self, command: Extension) -> str:
        """Run an emulator-only command on the control loop; its reply line."""
        kinds = ExtensionKind
        kind = command.kind
        if kind is kinds.STYLUS_HOLD:
            try:
                self._twin.hold_stylus(command.point)
            except InvalidInput as exc:
                return f"{extensions.ERROR}{exc}"
            return f"{extensions.OK}stylus held on {command.point}"
        if kind is kinds.STYLUS_RELEASE:
            self._twin.release_stylus()
            return f"{extensions.OK}stylus released"
        if kind is kinds.PROTECTIVE_STOP:
            if not self._robot.trigger_protective_stop():
                return f"{extensions.ERROR}{self._robot.last_error}"
            self._publish()
            return f"{extensions.OK}protective stop triggered"
        if kind is kinds.EMERGENCY_STOP:
            self._emergency_stop = True
            self._stop_program("emergency stop")
            self._robot_mode = RobotMode.POWER_OFF
            _log.warning("fault injected: emergency stop pressed (robot powered off)")
            self._publish()
            return f"{extensions.OK}emergency stop pressed"
        if kind is kinds.EMERGENCY_STOP_RELEASE:
            self._emergency_stop = False
            self._publish()
            return f"{extensions.OK}emergency stop released (power on, brake release, re-upload)"
        if kind is kinds.DROP_RTDE:
            with self._shared.lock:
                dropped = list(self._shared.rtde_sockets)
            for sock in dropped:
                with contextlib.suppress(OSError):
                    sock.shutdown(socket.SHUT_RDWR)
            _log.warning("fault injected: %d RTDE connections dropped", len(dropped))
            return f"{extensions.OK}{len(dropped)} RTDE connections dropped"
        _log.warning("fault injected: control loop stalled for %d ms", command.stall_ms)
        time.sleep(command.stall_ms / 1e3)
        return f"{extensions.OK}control loop stalled for {command.stall_ms} ms"

    def _run_extension(self, line: str) -> str:
        """An emulator-only dashboard line: parse it, run it on the control loop, reply."""
        command = extensions.parse(line)
        if isinstance(command, str):
            return command
        result: futures.Future[str] = futures.Future()

        def action() -> None:
            try:
                result.set_result(self._extension(command))
            except Exception as exc:  # the reply names it; the control loop goes on
                _log.exception("emulator command %r failed", line)
                result.set_result(f"{extensions.ERROR}{type(exc).__name__}: {exc}")

        self._queue(action)
        timeout = EXTENSION_TIMEOUT_S + command.stall_ms / 1e3
        try:
            return result.result(timeout)
        except futures.TimeoutError:
            return (
                f"{extensions.ERROR}the control loop did not run the command within "
                f"{timeout:g} s (a blocking command still running?)"
            )

    # ------------------------------------------------------------------ I/O threads

    def _spawn(self, target: Callable[..., None], *args: object) -> None:
        threading.Thread(target=target, args=args, daemon=True).start()

    def _track(self, sock: socket.socket) -> None:
        with self._sockets_lock:
            self._sockets.add(sock)

    def _accept(self, server: socket.socket, handler: Callable[[socket.socket], None]) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = server.accept()
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._track(conn)
            self._spawn(self._guarded, handler, conn)

    def _guarded(self, handler: Callable[[socket.socket], None], conn: socket.socket) -> None:
        try:
            handler(conn)
        except (OSError, rtde.ProtocolError, UnicodeDecodeError) as exc:
            if not self._stop.is_set():
                _log.info("connection closed: %s", exc)
        finally:
            with self._sockets_lock:
                self._sockets.discard(conn)
            with contextlib.suppress(OSError):
                conn.close()

    def _serve_dashboard(self, conn: socket.socket) -> None:
        conn.sendall((dashboard.GREETING + "\n").encode())
        buffer = b""
        while True:
            data = conn.recv(4096)
            if not data:
                return
            buffer += data
            while b"\n" in buffer:
                raw, buffer = buffer.split(b"\n", 1)
                with self._shared.lock:
                    view = self._shared.dashboard_view
                if view is None:
                    return
                line = raw.decode("utf-8", "replace")
                if extensions.is_extension(line):
                    conn.sendall((self._run_extension(line) + "\n").encode())
                    continue
                text, action = dashboard.reply(line, view)
                if action is not None and action is not dashboard.DashboardAction.CLOSE:
                    # As on a UR, the reply comes once the action is done ("Stopped" after
                    # the program stopped): a client's next step must not overtake it.
                    done = threading.Event()
                    self._queue(functools.partial(self._dashboard_action_then, action, done))
                    if not done.wait(DASHBOARD_ACTION_WAIT_S):
                        _log.warning("dashboard %s: not applied within %g s (loop stalled?)",
                                     action.value, DASHBOARD_ACTION_WAIT_S)  # fmt: skip
                conn.sendall((text + "\n").encode())
                if action is dashboard.DashboardAction.CLOSE:
                    return

    def _serve_script(self, conn: socket.socket) -> None:
        buffer = ""
        while True:
            data = conn.recv(65536)
            if not data:
                break
            buffer += data.decode("utf-8", "replace")
            program, buffer = split_program(buffer)
            if program is not None:
                self._queue(functools.partial(self._load_program, program))
        if buffer.strip():
            _log.warning("incomplete program on the script port ignored (%d chars)", len(buffer))

    def _serve_rtde(self, conn: socket.socket) -> None:
        reader = rtde.PacketReader()
        link = _RTDEConnection(conn, next(self._conn_ids))
        with self._shared.lock:
            self._shared.rtde_sockets.add(conn)
        self._spawn(self._rtde_sender, link)
        try:
            while True:
                data = conn.recv(65536)
                if not data:
                    return
                for kind, payload in reader.feed(data):
                    reply = self._rtde_packet(link, kind, payload)
                    if kind == rtde.PacketType.PAUSE:
                        link.streaming.clear()
                    if reply is not None:
                        link.send(reply)
                    if kind == rtde.PacketType.START:
                        link.streaming.set()  # after the reply: no data package precedes it
        finally:
            link.closed.set()
            link.streaming.set()  # wakes the sender, which sees ``closed`` and returns
            with self._shared.lock:
                self._shared.rtde_sockets.discard(conn)
                owned = [k for k, v in self._shared.input_owner.items() if v == link.conn_id]
                for name in owned:
                    del self._shared.input_owner[name]

    def _rtde_packet(self, link: _RTDEConnection, kind: int, payload: bytes) -> bytes | None:
        """Handle one client packet; the reply packet, or None."""
        types = rtde.PacketType
        if kind == types.REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", payload[:2])
            return rtde.encode_packet(kind, bytes([1 if version in (1, 2) else 0]))
        if kind == types.GET_URCONTROL_VERSION:
            return rtde.encode_packet(kind, struct.pack(">IIII", *self._config.version))
        if kind == types.SETUP_OUTPUTS:
            (requested,) = struct.unpack(">d", payload[:8])
            names = rtde.parse_names(payload[8:])
            _log.debug("RTDE output recipe at %g Hz: %s", requested, ",".join(names))
            self._capture_recipe("outputs", names)
            kinds = tuple(rtde.VARIABLES.get(n, "NOT_FOUND") for n in names)
            ok = "NOT_FOUND" not in kinds and 0.0 < requested <= MAX_FREQUENCY_HZ
            if ok:
                link.frequency = requested
                link.output = rtde.Recipe(1, names, kinds)
            return rtde.encode_packet(kind, rtde.setup_reply(1 if ok else 0, kinds))
        if kind == types.SETUP_INPUTS:
            names = rtde.parse_names(payload)
            self._capture_recipe("inputs", names)
            return rtde.encode_packet(kind, self._setup_inputs(link, names))
        if kind in (types.START, types.PAUSE):
            return rtde.encode_packet(kind, b"\x01")
        if kind == types.DATA_PACKAGE:
            recipe_id = payload[0] if payload else 0
            if not 1 <= recipe_id <= len(link.inputs):
                raise rtde.ProtocolError(f"data package for unknown input recipe {recipe_id}")
            values = link.inputs[recipe_id - 1].decode(payload[1:])
            with self._shared.lock:
                self._shared.inputs.update(values)
                for name in values:
                    self._shared.updates[name] = self._shared.updates.get(name, 0) + 1
            return None
        if kind == types.TEXT_MESSAGE:
            _log.info("RTDE text message from client: %r", payload)
            return None
        raise rtde.ProtocolError(f"unknown RTDE packet type {kind}")

    def _capture_recipe(self, direction: str, names: tuple[str, ...]) -> None:
        if self._config.capture_dir is None:
            return
        with self._capture_lock, (self._config.capture_dir / "recipes.txt").open("a") as sink:
            sink.write(f"{direction} {','.join(names)}\n")

    def _setup_inputs(self, link: _RTDEConnection, names: tuple[str, ...]) -> bytes:
        """The setup-inputs reply: a new recipe (ids 1..N per connection) owning ``names``,
        or id 0 with NOT_FOUND / IN_USE in place of the offending types."""
        shared = self._shared
        with shared.lock:
            kinds = tuple(
                "IN_USE"
                if shared.input_owner.get(n, link.conn_id) != link.conn_id
                else rtde.VARIABLES.get(n, "NOT_FOUND")
                if rtde.is_input(n)
                else "NOT_FOUND"
                for n in names
            )
            ok = "NOT_FOUND" not in kinds and "IN_USE" not in kinds
            if ok:
                for n in names:
                    shared.input_owner[n] = link.conn_id
        if not ok:
            _log.warning("RTDE input recipe refused: %s", dict(zip(names, kinds, strict=True)))
            return rtde.setup_reply(0, kinds)
        recipe = rtde.Recipe(len(link.inputs) + 1, names, kinds)
        link.inputs.append(recipe)
        return rtde.setup_reply(recipe.recipe_id, kinds)

    def _rtde_sender(self, link: _RTDEConnection) -> None:
        """Stream the output recipe: one package every ``500/frequency`` published periods."""
        shared, last, count = self._shared, -1, 0
        while not self._stop.is_set() and not link.closed.is_set():
            with shared.lock:
                while shared.sequence == last and not (self._stop.is_set() or link.closed.is_set()):
                    shared.published.wait(0.5)
                last, values = shared.sequence, shared.outputs
            if not link.streaming.is_set() and not link.streaming.wait(0.5):
                continue
            recipe = link.output
            if link.closed.is_set():
                return
            if recipe is None:
                continue
            count += 1
            if count % max(1, round(MAX_FREQUENCY_HZ / link.frequency)):
                continue
            try:
                link.send(recipe.encode(values))
            except OSError:
                return


class _RTDEConnection:
    """One RTDE client: its recipes, output rate and streaming state (shared by its reader
    and sender threads)."""

    def __init__(self, conn: socket.socket, conn_id: int) -> None:
        self.conn, self.conn_id = conn, conn_id
        self.inputs: list[rtde.Recipe] = []
        self.output: rtde.Recipe | None = None
        self.frequency = MAX_FREQUENCY_HZ
        self.streaming, self.closed = threading.Event(), threading.Event()
        self._send_lock = threading.Lock()

    def send(self, packet: bytes) -> None:
        """Send one packet (the reader's replies and the sender's data never interleave)."""
        with self._send_lock:
            self.conn.sendall(packet)


def split_program(buffer: str) -> tuple[str | None, str]:
    """The first complete program (``def name():`` ... a closing ``end`` at column 0) in
    ``buffer`` and what follows it; ``(None, buffer)`` while incomplete."""
    lines = buffer.split("\n")
    start = next((i for i, line in enumerate(lines) if line.startswith("def ")), None)
    if start is None:
        return None, buffer
    for i in range(start + 1, len(lines) - 1):
        if lines[i].rstrip() == "end":
            return "\n".join(lines[: i + 1]) + "\n", "\n".join(lines[i + 1 :])
    return None, buffer


_SAFETY_BITS = {
    SafetyMode.NORMAL: 1 << 0,
    SafetyMode.REDUCED: 1 << 1,
    SafetyMode.PROTECTIVE_STOP: (1 << 2) | (1 << 10),
    SafetyMode.RECOVERY: 1 << 3,
    SafetyMode.SAFEGUARD_STOP: (1 << 4) | (1 << 10),
    SafetyMode.SYSTEM_EMERGENCY_STOP: (1 << 5) | (1 << 7) | (1 << 10),
    SafetyMode.ROBOT_EMERGENCY_STOP: (1 << 6) | (1 << 7) | (1 << 10),
    SafetyMode.VIOLATION: (1 << 8) | (1 << 10),
    SafetyMode.FAULT: (1 << 9) | (1 << 10),
}


def safety_status_bits(mode: SafetyMode) -> int:
    """RTDE ``safety_status_bits`` for a safety mode (bit 0 normal, 1 reduced, 2 protective
    stopped, 3 recovery, 4 safeguard stopped, 5 system e-stop, 6 robot e-stop, 7 e-stopped,
    8 violation, 9 fault, 10 stopped due to safety)."""
    return _SAFETY_BITS.get(mode, 1 << 10)
