// The fixed safety bar: STOP and RETRACT always in reach, the session's safety state in words,
// the tracking, contact and compensation indicators and the force budget, from the live stream.

import { request } from "./api.js";
import { fill, h } from "./dom.js";
import { clock, num } from "./format.js";

/** SAFETY.md req 1's default: contact force above this aborts [N]; replaced by the limit the
 * controller really uses (GET /api/v1/safety/limits) as soon as the server answers. */
let FORCE_ABORT_N = 45;

export const STATE_WORDS = {
  idle: "Idle: nothing planned",
  calibrated: "Setting up: calibration chosen",
  registered: "Setting up: registration chosen",
  target_set: "Setting up: target chosen, no plan",
  planned: "Plan previewed: waiting for the operator's confirmation",
  approaching: "Approaching the head",
  zeroing: "Zeroing the force sensor just off the head",
  in_contact: "In contact: force control and head tracking",
  hold: "HELD: the robot is paused",
  retracting: "Retracting the coil",
  done: "Done: the coil is retracted",
  fault: "FAULT: the robot is stopped",
};

const MOVING = new Set(["approaching", "zeroing", "in_contact", "hold", "retracting"]);

const INDICATORS = [
  ["TRACKING_FRESH", "Tracking", "fresh", "stale"],
  ["COIL_VISIBLE", "Coil marker", "visible", "not seen"],
  ["HEAD_VISIBLE", "Head marker", "visible", "not seen"],
  ["IN_CONTACT", "Contact", "IN CONTACT", "no contact"],
  ["COMPENSATION_ON", "Compensation", "ON", "OFF"],
];
const SAFETY_EVENTS = new Set(["safety", "robot", "server_lost", "error"]);

export function mountSafetyBar(element, control, live) {
  let telemetry = live.latest;
  let lastSafety = null;
  request("GET", "/safety/limits").then((limits) => {
    FORCE_ABORT_N = limits.force_abort_n;
    render();
  }).catch(() => {});  // the default stands; the bar says which limit it shows

  const stop = h("button", { class: "stop", type: "button", "data-testid": "stop",
    title: "Stop the robot now (Space or Escape)", onclick: () => control.stop("button") },
  "STOP", h("small", {}, "Space / Esc"));
  const retract = h("button", { class: "retract", type: "button", "data-testid": "retract",
    title: "Back the coil off the head", onclick: () => control.retract() }, "RETRACT");
  const state = h("div", { class: "state", "data-testid": "safety-state" });
  const indicators = h("div", { class: "indicators" });
  const force = h("div", { class: "force", "data-testid": "force-budget" });
  const reply = h("div", { class: "reply", "data-testid": "stop-reply" });
  fill(element, h("div", { class: "buttons" }, stop, retract),
    h("div", { class: "words" }, state, reply), indicators, force);

  function render() {
    const flags = new Set(telemetry ? telemetry.flags : []);
    const name = telemetry ? telemetry.session_state : (control.workerSession || {}).state;
    const moving = MOVING.has(name) || flags.has("CALIBRATING");
    element.classList.toggle("moving", moving);
    element.classList.toggle("fault", name === "fault");
    retract.disabled = control.activeSession === null;
    const cause = (control.workerSession || {}).cause;
    let words = flags.has("CALIBRATING") ? "Calibration run: the robot moves through its poses"
      : (STATE_WORDS[name] || (name ? `State ${name}` : "No telemetry from the worker"));
    if (!live.connected && live.downSince) {
      words = `UNKNOWN since ${clock(live.downSince)} (no live data); last known: ${words}`;
    }
    fill(state,
      h("span", { class: "name", "data-state": name || "" }, name || "—"),
      h("span", {}, words + (cause && name === "fault" ? `: ${cause}` : "")),
      lastSafety ? h("span", { class: "last-safety" },
        `Last safety event ${clock(lastSafety.at)}: ${lastSafety.message}`) : null);
    fill(indicators, INDICATORS.map(([flag, label, on, off]) => {
      const set = flags.has(flag);
      const kind = set ? "ok" : (moving && flag !== "COMPENSATION_ON" && flag !== "IN_CONTACT" ? "bad" : "off");
      return h("div", { class: `indicator ${kind}`, "data-flag": flag, "data-on": String(set) },
        h("span", { class: "label" }, label), h("strong", {}, set ? on : off));
    }));
    const fc = telemetry ? telemetry.force_meas_n : null;
    const share = fc === null || fc === undefined ? 0 : Math.min(1, fc / FORCE_ABORT_N);
    const level = share < 0.5 ? "ok" : share < 0.8 ? "warn" : "bad";
    const measured = fc !== null && fc !== undefined;
    fill(force,
      h("span", { class: "label" }, `Contact force of the ${FORCE_ABORT_N} N abort`),
      h("div", { class: "bar" }, h("div", { class: `used ${level}`, style: `width: ${(share * 100).toFixed(1)}%` })),
      h("span", { class: "value" }, measured ? `F_c ${num(fc, "N")} (${(share * 100).toFixed(0)} %)`
        : "F_c: none (not in contact)"));
    const stopReply = control.stopReply;
    fill(reply, stopReply ? h("span", { class: stopReply.ok ? "" : "failed" }, stopReply.text) : null,
      control.error ? h("span", { class: "failed" }, control.error) : null);
  }

  let pending = false;
  const schedule = () => {
    if (pending) return;
    pending = true;
    requestAnimationFrame(() => { pending = false; render(); });
  };
  live.on("telemetry", (message) => { telemetry = message; schedule(); });
  live.on("status", schedule);
  live.on("event", (message) => {
    if (SAFETY_EVENTS.has(message.event)) {
      lastSafety = { at: new Date(), message: message.message };
      schedule();
    }
  });
  control.on(schedule);
  render();
}
