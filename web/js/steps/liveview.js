// Step 7, live view and finish: plots over a scrolling 20 s window at the live rate, the
// session's commands (hold, resume, retract, finish, abort), the event log.

import * as api from "../api.js";
import { fill, h } from "../dom.js";
import { clock, toDeg, toMm, when } from "../format.js";
import { LivePlot } from "../plot.js";
import { STATE_WORDS } from "../safetybar.js";
import { action, badge, note, slot } from "../ui.js";

const SESSION_POLL_MS = 1000;
const EVENT_LIMIT = 200;
const WINDOW_S = 20;

const PLOTS = [
  { title: "Errors e, e_n, e_p", unit: "mm", digits: 2, series: [
    { key: "e_m", label: "e", convert: (m) => toMm(m.e_m) },
    { key: "e_n_m", label: "e_n", convert: (m) => toMm(m.e_n_m) },
    { key: "e_p_m", label: "e_p", convert: (m) => toMm(m.e_p_m) }] },
  { title: "Force: commanded F and measured F_c", unit: "N", digits: 1, series: [
    { key: "force_cmd_n", label: "F", convert: (m) => m.force_cmd_n },
    { key: "force_meas_n", label: "F_c", convert: (m) => m.force_meas_n }] },
  { title: "|τ_c| / F_c", unit: "mm", digits: 2, series: [
    { key: "tau_over_fc_m", label: "|τ_c|/F_c", convert: (m) => toMm(m.tau_over_fc_m) }] },
  { title: "θ (angle between F1 and F2')", unit: "°", digits: 2, series: [
    { key: "theta_rad", label: "θ", convert: (m) => toDeg(m.theta_rad) }] },
];

/** Operator commands: label, API path, the worker's event name, button style. */
const COMMANDS = [
  ["Hold", "hold", "Hold", ""],
  ["Resume", "resume", "Resume", "primary"],
  ["Retract", "retract", "Retract", "warn"],
  ["Finish (retract, completed)", "finish", "Finish", "primary"],
  ["Reset (plan again)", "reset", "Reset", ""],
];

function eventRow(at, kind, message) {
  return h("li", {}, h("time", {}, at), " ", h("span", { class: "kind" }, kind), " ", message);
}

export const liveStep = {
  key: "live",
  title: "Live & finish",
  done: (s) => Boolean(s.session && s.session.ended_at),
  summary: (s) => (s.session && s.session.ended_at ? `session ${s.session.id}: ${s.session.outcome}` : "in contact, then retract and finish"),

  mount(body, { wf, ctx, side, goTo }) {
    const session = wf.state.session;
    if (!session || !session.started_at) {
      fill(body, note("Confirm a plan first: the live view follows the session on the robot.", "warn"));
      return undefined;
    }
    const id = session.id;
    const where = slot();
    const status = h("div", { class: "session-status", "data-testid": "session-status" });
    const buttons = h("div", { class: "row" });
    const plots = h("div", { class: "plots" });
    const events = h("ol", { class: "events", "data-testid": "event-log" });
    fill(body, status, buttons, where, plots);
    fill(side, h("h3", {}, "Event log"), events);

    const live = PLOTS.map((spec) => new LivePlot(plots, { ...spec, windowS: WINDOW_S }));
    const offTelemetry = ctx.live.on("telemetry", (message) => live.forEach((plot) => plot.push(message)));
    const offEvent = ctx.live.on("event", (message) => {
      if (message.event === "reply") return; // a command's acknowledgement: its result shows elsewhere
      events.prepend(eventRow(clock(new Date()), message.event, message.message));
      while (events.children.length > EVENT_LIMIT) events.lastChild.remove();
    });
    api.get(`/sessions/${id}/events`).then((stored) => { // newest first, after the live ones
      for (const entry of stored.slice(-EVENT_LIMIT).reverse()) {
        events.append(eventRow(when(entry.t_utc).slice(11), entry.kind, entry.payload.message || ""));
      }
    }, (error) => events.append(h("li", { class: "bad-text" }, `Stored events: ${error.detail}`)));

    const commandButtons = COMMANDS.map(([label, path, name, kind]) => {
      const button = action(label, where, async () => {
        await api.post(`/sessions/${id}/${path}`);
        if (path === "reset") {
          wf.set({ preview: null });
          goTo("plan");
        }
        await ctx.control.poll();
      }, { class: kind, "data-command": name });
      return [name, button];
    });
    const abort = action("Abort session", where, async () => {
      await api.post(`/sessions/${id}/abort`, { reason: "aborted by the operator in the live view" });
      wf.set({ session: await api.get(`/sessions/${id}`) });
      await ctx.control.poll();
    }, { class: "warn", "data-testid": "abort" });
    const after = h("span");
    fill(buttons, commandButtons.map(([, b]) => b), abort, after);

    function render() {
      const s = wf.state.session;
      const control = ctx.control;
      const onRobot = control.activeSession === id;
      const worker = onRobot ? control.workerSession : null;
      const allowed = new Set(worker ? worker.allowed : []);
      for (const [name, button] of commandButtons) button.disabled = !allowed.has(name) || (name === "Resume" && !control.holding);
      abort.disabled = Boolean(s.ended_at);
      const state = worker ? worker.state : s.state;
      fill(status,
        h("span", {}, `Session ${id}: `),
        h("strong", { "data-testid": "session-state" }, state),
        ` ${STATE_WORDS[state] || ""}`,
        worker && worker.cause ? ` (${worker.cause})` : "",
        worker && worker.held_because ? h("span", { "data-testid": "held-because" }, ` (held: ${worker.held_because}; Resume once it is watched again)`) : "",
        s.ended_at ? [" ", badge(`ended: ${s.outcome}`, s.outcome === "completed" ? "ok" : "warn", { "data-testid": "session-outcome" })] : "");
      fill(after, s.ended_at ? [
        h("a", { href: `#/review/${id}`, class: "button", "data-testid": "open-review" }, "Open in review"),
        h("button", { type: "button", onclick: () => { wf.newSession(); goTo("plan"); } }, "Start another session (same setup)")] : null);
    }
    const offControl = ctx.control.on(render);
    async function poll() {
      try {
        const stored = await api.get(`/sessions/${id}`);
        const s = wf.state.session;
        if (stored.state !== s.state || stored.outcome !== s.outcome || stored.ended_at !== s.ended_at) {
          wf.set({ session: stored });
        }
      } catch (error) {
        fill(where, note(`Session status: ${error.detail}`, "bad"));
      }
      render();
    }
    const timer = setInterval(poll, SESSION_POLL_MS);
    render();
    return () => {
      clearInterval(timer);
      offTelemetry();
      offEvent();
      offControl();
      live.forEach((plot) => plot.destroy());
    };
  },
};
