// Home: the robot, tracker and worker health, the recorder, and who holds the control lock.

import * as api from "../api.js";
import { fill, h } from "../dom.js";
import { num, point, sec } from "../format.js";
import { lockWidget } from "../lockwidget.js";
import { badge, errorView } from "../ui.js";

const POLL_MS = 2000;

function row(label, value) {
  return h("div", { class: "kv" }, h("span", { class: "label" }, label), h("span", {}, value));
}

function yesNo(value, yes, no, bad = true) {
  return badge(value ? yes : no, value ? "ok" : bad ? "bad" : "off");
}

function healthCard(health) {
  const worker = health.worker;
  return h("section", { class: "card", "data-testid": "health" },
    h("h2", {}, "Console ", badge(health.status === "ok" ? "ok" : "degraded", health.status === "ok" ? "ok" : "bad")),
    row("Worker", yesNo(worker.alive, `alive (pid ${worker.pid})`, `down: ${worker.reason || "not running"}`)),
    row("Worker heartbeat", sec(worker.heartbeat_age_s, 3) + " ago"),
    row("Telemetry age", `${num(health.telemetry_age_s === null ? null : health.telemetry_age_s * 1e3, "ms", 0)} (ok below 500 ms)`),
    row("Database", yesNo(health.database.reachable, "reachable", `unreachable: ${health.database.error}`)),
    row("Recorder", health.recorder.recording_session_id === null ? "idle"
      : `recording session ${health.recorder.recording_session_id}`),
    row("Rows written / lost", `${health.recorder.rows_written} / ${health.recorder.rows_lost} rows`),
    row("Uptime", sec(health.uptime_s, 0)));
}

function robotCard(robot) {
  const pose = robot.tcp_pose;
  const wrench = robot.wrench_meas;
  return h("section", { class: "card", "data-testid": "robot" },
    h("h2", {}, "Robot"),
    row("Backend", robot.backend),
    row("Worker", yesNo(robot.worker_alive, "alive", "down")),
    row("Can move", yesNo(robot.can_move, "yes", "no")),
    row("TCP position (base)", pose ? point(pose.slice(0, 3)) : "—"),
    row("Measured force", wrench ? num(Math.hypot(...wrench.slice(0, 3)), "N") : "—"));
}

function trackerCard(tracker) {
  return h("section", { class: "card", "data-testid": "tracker" },
    h("h2", {}, "Tracker"),
    row("Backend", tracker.backend),
    row("Frame", tracker.frame === null ? "—" : String(tracker.frame)),
    row("Tracking", yesNo(tracker.fresh, "fresh", "stale")),
    row("Coil marker", yesNo(tracker.coil_visible, "visible", "not seen")),
    row("Head marker", yesNo(tracker.head_visible, "visible", "not seen", false)));
}

export function mountHome(view, ctx) {
  const cards = h("div", { class: "grid" });
  const lock = lockWidget(ctx.control);
  const active = h("div", { "data-testid": "active-session" });
  fill(view, h("h1", {}, "Home"),
    h("section", { class: "card" }, h("h2", {}, "Control"), lock.element, active), cards);

  const offControl = ctx.control.on((control) => {
    const id = control.activeSession;
    fill(active, id === null ? "No session is on the robot."
      : h("span", {}, `Session ${id} is on the robot: `, h("a", { href: "#/session" }, "open the live view")));
  });

  async function refresh() {
    // health answers without a token: it says whether the server is there at all
    const parts = await Promise.allSettled([
      api.request("GET", "/health", { auth: false }), api.get("/robot"), api.get("/tracker")]);
    const [health, robot, tracker] = parts;
    fill(cards,
      health.status === "fulfilled" ? healthCard(health.value) : errorView(health.reason, "Console health"),
      robot.status === "fulfilled" ? robotCard(robot.value) : errorView(robot.reason, "Robot status"),
      tracker.status === "fulfilled" ? trackerCard(tracker.value) : errorView(tracker.reason, "Tracker status"));
  }
  refresh();
  const timer = setInterval(refresh, POLL_MS);
  return () => {
    clearInterval(timer);
    offControl();
    lock.destroy();
  };
}
