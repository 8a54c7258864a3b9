// One recorded session: the overview plots (min/max bands of the whole session, first, so a
// long session opens at once), the events on the timeline, details of a dragged range on
// demand, the replay, the report's figures (computed last: seconds for a long session), and
// the exports (CSV, JSON, BIDS zip) through one-time download links. When the overview is
// drawn the page sets data-drawn on it and the performance mark "coilpilot:overview-drawn".

import * as api from "../api.js";
import { fill, h, table } from "../dom.js";
import { clock, mm, num, sec, toDeg, toMm, when } from "../format.js";
import { timePlot } from "../plot.js";
import { replay } from "../replay.js";
import { badge, errorView, newest, note, run, slot } from "../ui.js";

const OVERVIEW_POINTS = 500;
const DETAIL_ROWS = 3000;
const MAX_RATE_HZ = 500;

/** The plotted quantities: column, label, conversion from SI. */
const QUANTITIES = [
  { title: "Errors e, e_n, e_p", unit: "mm", columns: [["e_m", "e", toMm], ["e_n_m", "e_n", toMm], ["e_p_m", "e_p", toMm]] },
  { title: "Force: commanded F and measured F_c", unit: "N", columns: [["force_cmd_n", "F", (v) => v], ["force_meas_n", "F_c", (v) => v]] },
  { title: "|τ_c| / F_c", unit: "mm", columns: [["tau_over_fc_m", "|τ_c|/F_c", toMm]] },
  { title: "θ", unit: "°", columns: [["theta_rad", "θ", toDeg]] },
];

/** Event kinds drawn on the timeline, and their short label. */
function markLabel(entry) {
  const p = entry.payload || {};
  if (entry.kind === "session.state") return p.state;
  if (entry.kind === "safety.trip") return "safety";
  if (entry.kind === "robot.stop_requested") return "STOP";
  if (entry.kind === "robot.state") return "robot";
  if (entry.kind === "session.command") return p.command;
  if (entry.kind === "session.ended") return `ended: ${p.outcome}`;
  return null;
}

/** A payload value in few characters: floats to 4 significant digits, rounding noise as 0. */
function short(value) {
  if (typeof value === "number" && !Number.isInteger(value)) {
    return Math.abs(value) < 1e-9 ? "0" : String(Number(value.toPrecision(4)));
  }
  return typeof value === "object" ? JSON.stringify(value) : String(value);
}

/** An event's payload in one short line. */
function what(entry) {
  const p = entry.payload || {};
  if (p.message) return p.message;
  const text = Object.entries(p).map(([k, v]) => `${k}=${short(v)}`).join(", ");
  return text.length > 140 ? `${text.slice(0, 140)}…` : text;
}

function report(r) {
  const kv = (label, value) => h("div", {}, h("span", { class: "label" }, label), h("strong", {}, value));
  return h("div", { "data-testid": "report" },
    h("div", { class: "figures" },
      kv("Outcome", `${r.outcome || "—"}${r.interrupted ? " (interrupted)" : ""}`),
      kv("Duration (rows)", sec(r.duration_s)),
      kv("Wall duration", sec(r.wall_duration_s)),
      kv("Contact time", sec(r.contact_time_s)),
      kv("Time to e < 3 mm", sec(r.time_to_e_below_3mm_s, 2)),
      kv("Final e / e_n / e_p (last 1 s)", `${mm(r.final_e_m, 2)} / ${mm(r.final_e_n_m, 2)} / ${mm(r.final_e_p_m, 2)}`),
      kv("Final |τ_c|/F_c", mm(r.final_tau_over_fc_m, 2)),
      kv("∫ F_c dt", num(r.force_time_integral_n_s, "N·s")),
      kv("Max F_c (raw / filtered)", `${num(r.max_contact_force_n, "N")} / ${num(r.max_contact_force_filtered_n, "N")}`),
      kv("F_c in force control", `${num(r.force_control_mean_n, "N", 2)} ± ${num(r.force_control_std_n, "N", 2)}`),
      kv("Safety events", String(r.safety_event_count)),
      kv("Rows stored / missing", `${r.samples_stored} / ${r.samples_missing} rows`)),
    r.lossy ? note("Telemetry is incomplete: figures skip the gaps.", "warn") : null,
    (r.notes || []).length ? h("ul", { class: "notes" }, r.notes.map((n) => h("li", {}, n))) : null);
}

/**
 * An export through a one-time download link (POST .../export/tickets, valid 60 s, used
 * once): the browser downloads it like any file, this page never holds it.
 */
async function download(where, id, body, label, button) {
  await run(where, `Export ${label}`, async () => {
    const link = await api.post(`/sessions/${id}/export/tickets`, body);
    const a = h("a", { href: link.url, download: link.filename, hidden: true });
    document.body.append(a);
    a.click();
    a.remove();
    fill(where, h("p", { class: "hint" }, `${label}: ${link.filename} is downloading; the browser shows its progress.`));
  }, button);
}

export function mountReviewSession(view, _ctx, id) {
  const head = h("div");
  const plots = h("div", { class: "plots", "data-testid": "overview" });
  const detail = h("div", { class: "plots", "data-testid": "detail" });
  const replayBox = h("div");
  const eventsBox = h("div", { "data-testid": "events" });
  const reportBox = h("div", {}, note("Computing the report (a long session takes a few seconds)…", "info"));
  const exportSlot = slot();
  const where = slot();
  const made = []; // the overview plots
  let details = []; // the plots of the dragged range
  let marks = [];
  let cursor = null;

  const exportButton = (format, label, text) => h("button", { type: "button", "data-testid": `export-${format}`,
    onclick: (event) => download(exportSlot, id, { format }, label, event.currentTarget) }, text);
  const exports = h("div", { class: "row", "data-testid": "exports" },
    exportButton("csv", "CSV", "Export CSV"), exportButton("json", "JSON", "Export JSON"),
    exportButton("bids", "BIDS zip", "Export BIDS (zip)"),
    h("span", { class: "hint" }, "Every row at 500 Hz (a 30-minute session is about 420 MB of CSV); BIDS at 50 Hz."));

  fill(view,
    h("div", { class: "page-head" }, h("h1", {}, `Review: session ${id}`), h("a", { href: "#/review" }, "← all sessions")),
    where, head,
    h("section", { class: "card" }, h("h2", {}, "Export"), exports, exportSlot),
    h("div", { class: "columns review" },
      h("section", { class: "card" }, h("h2", {}, "Whole session (min–max per span)"),
        h("p", { class: "hint" }, "Drag across a plot for the rows of that range; vertical lines are events."), plots, detail),
      h("section", { class: "card" }, h("h2", {}, "Replay"), replayBox, h("h2", {}, "Report"), reportBox)),
    h("section", { class: "card" }, h("h2", {}, "Events"), eventsBox));

  const redraw = () => [...made, ...details].forEach((p) => p.redraw());
  const allMarks = () => (cursor === null ? marks : [...marks, { t: cursor, color: "#d9480f", width: 2, label: "" }]);

  const fetchRange = newest((t0, t1, rate, fields) => run(detail, "Rows of the range", () => api.get(`/sessions/${id}/telemetry`,
    { format: "json", t_from: t0.toFixed(4), t_to: t1.toFixed(4), rate_hz: rate.toFixed(3), fields })));

  async function showDetail(t0, t1) {
    const rate = Math.min(MAX_RATE_HZ, DETAIL_ROWS / Math.max(t1 - t0, 1e-3));
    details.forEach((p) => p.destroy());
    details = [];
    fill(detail, note(`Loading the rows from ${sec(t0, 2)} to ${sec(t1, 2)}…`, "info"));
    const fields = QUANTITIES.flatMap((q) => q.columns.map(([c]) => c)).join(",");
    const reply = await fetchRange(t0, t1, rate, fields);
    if (!reply) return;
    fill(detail, h("h3", {}, `Rows ${sec(t0, 2)} to ${sec(t1, 2)} at ${num(rate, "Hz", 0)} (${reply.rows.length} rows)`));
    const index = Object.fromEntries(reply.columns.map((c, i) => [c, i]));
    const x = reply.rows.map((r) => r[index.t_s]);
    for (const q of QUANTITIES) {
      details.push(timePlot(detail, { title: q.title, unit: q.unit, x, marks: allMarks,
        series: q.columns.map(([column, label, convert]) => ({ label, values: reply.rows.map((r) => {
          const v = r[index[column]];
          return v === null ? null : convert(v);
        }) })) }));
    }
  }

  async function load() {
    const [session, overview] = await Promise.all([
      api.get(`/sessions/${id}`), api.get(`/sessions/${id}/overview`, { points: OVERVIEW_POINTS })]);
    fill(head, h("section", { class: "card", "data-testid": "review-head" },
      h("p", {}, `Subject ${session.subject_id}; created ${when(session.created_at)}, started ${when(session.started_at)}, ended ${when(session.ended_at)}; `,
        "state ", h("strong", {}, session.state), ", outcome ",
        session.outcome ? badge(session.outcome, session.outcome === "completed" ? "ok" : "warn") : "—",
        `; calibration ${session.calibration_id}, registration ${session.registration_id}, target ${session.target_id}.`)));
    if (!overview.points) {
      fill(plots, note("No telemetry was recorded for this session.", "info"));
      fill(replayBox);
      return null;
    }
    const x = overview.t_first_s.map((t, i) => (t + overview.t_last_s[i]) / 2);
    for (const q of QUANTITIES) {
      made.push(timePlot(plots, {
        title: q.title, unit: q.unit, x, marks: allMarks, syncKey: `review-${id}`,
        onSelect: (t0, t1) => { showDetail(t0, t1); player.seek(t0); },
        series: q.columns.map(([column, label, convert]) => ({
          label,
          lower: overview.min[column].map((v) => (v === null ? null : convert(v))),
          upper: overview.max[column].map((v) => (v === null ? null : convert(v))),
        })),
      }));
    }
    // drawn: uPlot paints before the next frame; the marker is what bench/review.py times
    requestAnimationFrame(() => {
      performance.mark("coilpilot:overview-drawn");
      plots.dataset.drawn = "true";
    });
    const tFirst = overview.t_first_s[0];
    const tLast = overview.t_last_s[overview.t_last_s.length - 1];
    const player = replay(id, tFirst, tLast, (t) => { cursor = t; redraw(); });
    fill(replayBox, player.element);
    return { overview, player, tFirst };
  }

  function showEvents(entries, loaded) {
    // worker events carry their t_s; the others are placed by the host's monotonic clock
    // (telemetry's mono_s and the log's t_mono_ns are the same clock); no telemetry: no t
    const offset = loaded ? loaded.overview.t_first_s[0] - loaded.overview.min.mono_s[0] : null;
    const timeOf = (e) => {
      if (typeof e.payload.t_s === "number") return e.payload.t_s;
      return offset === null || offset === undefined ? null : e.t_mono_ns / 1e9 + offset;
    };
    marks = entries.map((e) => ({ t: timeOf(e), label: markLabel(e) }))
      .filter((m) => m.t !== null && m.label !== null && m.label !== undefined)
      .map((m) => ({ ...m, color: m.label === "safety" || m.label === "STOP" ? "#c92a2a" : "rgba(90,90,90,0.7)" }));
    redraw();
    fill(eventsBox, table(["Clock", "t", "Kind", "What", ""], entries.map((e) => [
      h("span", { class: "nowrap", title: when(e.t_utc) }, clock(new Date(e.t_utc))),
      h("span", { class: "nowrap" }, sec(timeOf(e), 2)), e.kind, what(e),
      loaded && timeOf(e) !== null
        ? h("button", { type: "button", class: "quiet", onclick: () => loaded.player.seek(timeOf(e)) }, "Show") : ""]),
    { class: "compact" }));
  }

  let player = null;
  load().then(async (loaded) => {
    player = loaded ? loaded.player : null;
    try {
      showEvents(await api.get(`/sessions/${id}/events`), loaded);
    } catch (error) {
      fill(eventsBox, errorView(error, "Events"));
    }
  }, (error) => fill(where, errorView(error, "Open the session")))
    .finally(() => api.get(`/sessions/${id}/report`)
      .then((r) => fill(reportBox, report(r)), (error) => fill(reportBox, errorView(error, "Report"))));

  return () => {
    if (player) player.destroy();
    [...made, ...details].forEach((p) => p.destroy());
  };
}
