// The replay of a recorded session: a time scrubber; at the chosen time the coil pose, the
// target and the errors as numbers, and a top and a side view of the coil's path drawn on a
// canvas (robot base frame). The rows come from GET .../telemetry for a short window.

import * as api from "./api.js";
import { fill, h } from "./dom.js";
import { deg, mm, num, point, sec } from "./format.js";

const TRAIL_S = 3;
const TRAIL_RATE_HZ = 20;
const AXIS_DRAWN_M = 0.03;
const PLAY_STEP_S = 0.2;
const FIELDS = "tcp_pose,target_pose,e_m,e_n_m,e_p_m,force_cmd_n,force_meas_n,theta_rad,session_state,phase,flags";

/** The tool z axis (3,) of a UR rotation vector (Rodrigues). */
function toolAxis(rx, ry, rz) {
  const angle = Math.hypot(rx, ry, rz);
  if (angle < 1e-12) return [0, 0, 1];
  const [kx, ky, kz] = [rx / angle, ry / angle, rz / angle];
  const c = Math.cos(angle);
  const s = Math.sin(angle);
  return [s * ky + (1 - c) * kx * kz, -s * kx + (1 - c) * ky * kz, c + (1 - c) * kz * kz];
}

function rowsAsObjects(reply) {
  return reply.rows.map((values) => Object.fromEntries(reply.columns.map((name, i) => [name, values[i]])));
}

function position(row, prefix) {
  const xyz = [row[`${prefix}_x_m`], row[`${prefix}_y_m`], row[`${prefix}_z_m`]];
  return xyz.every((v) => typeof v === "number") ? xyz : null;
}

function axisOf(row, prefix) {
  const r = [row[`${prefix}_rx_rad`], row[`${prefix}_ry_rad`], row[`${prefix}_rz_rad`]];
  return r.every((v) => typeof v === "number") ? toolAxis(...r) : null;
}

/** Draw one projection (axes i, j of the base frame) of the trail, coil and target. */
function drawView(ctx, box, rows, i, j, names) {
  const { x0, y0, w, hgt } = box;
  const points = [];
  for (const row of rows) {
    const coil = position(row, "tcp");
    const target = position(row, "target");
    if (coil) points.push(coil);
    if (target) points.push(target);
  }
  ctx.strokeStyle = "#ccc";
  ctx.strokeRect(x0, y0, w, hgt);
  ctx.fillStyle = "#333";
  ctx.fillText(`${names[0]} → [mm], ${names[1]} ↑ [mm]`, x0 + 4, y0 + 12);
  if (!points.length) {
    ctx.fillText("no pose in this window", x0 + 4, y0 + 28);
    return;
  }
  const lo = [Math.min(...points.map((p) => p[i])), Math.min(...points.map((p) => p[j]))];
  const hi = [Math.max(...points.map((p) => p[i])), Math.max(...points.map((p) => p[j]))];
  const span = Math.max(hi[0] - lo[0], hi[1] - lo[1], 0.04) * 1.4; // equal scale, ≥ 40 mm
  const mid = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2];
  const scale = Math.min(w, hgt - 20) / span; // px per m
  const px = (p) => [x0 + w / 2 + (p[i] - mid[0]) * scale, y0 + 10 + (hgt - 10) / 2 - (p[j] - mid[1]) * scale];
  // the coil's trail
  ctx.strokeStyle = "#1f6feb88";
  ctx.beginPath();
  rows.map((row) => position(row, "tcp")).filter(Boolean).forEach((p, k) => {
    const [u, v] = px(p);
    if (k === 0) ctx.moveTo(u, v);
    else ctx.lineTo(u, v);
  });
  ctx.stroke();
  const last = rows[rows.length - 1];
  for (const [prefix, color] of [["target", "#d9480f"], ["tcp", "#1f6feb"]]) {
    const p = position(last, prefix);
    const axis = axisOf(last, prefix);
    if (!p) continue;
    const [u, v] = px(p);
    ctx.fillStyle = color;
    ctx.beginPath();
    ctx.arc(u, v, 4, 0, 2 * Math.PI);
    ctx.fill();
    if (axis) {
      const tip = px(p.map((value, k) => value + axis[k] * AXIS_DRAWN_M));
      ctx.strokeStyle = color;
      ctx.beginPath();
      ctx.moveTo(u, v);
      ctx.lineTo(...tip);
      ctx.stroke();
    }
  }
  // a 10 mm scale bar
  ctx.strokeStyle = "#333";
  ctx.beginPath();
  ctx.moveTo(x0 + 8, y0 + hgt - 8);
  ctx.lineTo(x0 + 8 + 0.01 * scale, y0 + hgt - 8);
  ctx.stroke();
  ctx.fillStyle = "#333";
  ctx.fillText("10 mm", x0 + 12 + 0.01 * scale, y0 + hgt - 4);
}

/**
 * Mount the replay for a session whose rows span [tFirst, tLast] [s]; `onTime(t)` is told
 * the time shown (for the cursor on the plots). Returns {element, seek(t), destroy()}.
 */
export function replay(sessionId, tFirst, tLast, onTime) {
  const scrubber = h("input", { type: "range", min: String(tFirst), max: String(tLast), step: "0.01",
    value: String(tFirst), "data-testid": "scrubber", "aria-label": "Replay time" });
  const timeText = h("span", { "data-testid": "replay-time" });
  const play = h("button", { type: "button" }, "Play");
  const numbers = h("div", { class: "figures", "data-testid": "replay-numbers" });
  const canvas = h("canvas", { class: "replay-canvas", width: 720, height: 300 });
  const element = h("div", { class: "replay" },
    h("div", { class: "row" }, play, scrubber, timeText), numbers,
    h("p", { class: "hint" }, `Coil (blue) and target (orange) with their axes; the coil's path over the last ${TRAIL_S} s. Robot base frame: top view x–y, side view x–z.`),
    canvas);

  let wanted = tFirst;
  let busy = false;
  let playing = null;

  async function show() {
    if (busy) return;
    busy = true;
    const t = wanted;
    try {
      const reply = await api.get(`/sessions/${sessionId}/telemetry`, {
        format: "json", fields: FIELDS, rate_hz: TRAIL_RATE_HZ,
        // rounded outward: a bound rounded to the nearest 0.1 ms could leave out the first row
        t_from: (Math.floor(Math.max(tFirst, t - TRAIL_S) * 1e4) / 1e4).toFixed(4),
        t_to: (Math.ceil(Math.max(t, tFirst + 0.001) * 1e4) / 1e4).toFixed(4),
      });
      render(t, rowsAsObjects(reply));
    } catch (error) {
      fill(numbers, h("div", { class: "error" }, `Replay: ${error.detail}`));
    } finally {
      busy = false;
    }
    if (wanted !== t) show(); // the scrubber moved meanwhile
  }

  function render(t, rows) {
    timeText.textContent = `t = ${sec(t, 2)} (${sec(t - tFirst, 2)} into the recording)`;
    onTime(t);
    const row = rows[rows.length - 1];
    if (!row) {
      fill(numbers, h("p", {}, `No row stored within ${TRAIL_S} s before this time.`));
      drawAll([]);
      return;
    }
    const coil = position(row, "tcp");
    const target = position(row, "target");
    const gap = coil && target ? Math.hypot(...coil.map((v, k) => v - target[k])) : null;
    const cell = (label, value, key) => h("div", {}, h("span", { class: "label" }, label), h("strong", { "data-replay": key }, value));
    fill(numbers,
      cell("Row time", sec(row.t_s, 2), "t_s"),
      cell("State / phase", `${row.session_state} / ${row.phase || "—"}`, "state"),
      cell("Coil (TCP)", point(coil), "coil"),
      cell("Target", point(target), "target"),
      cell("Coil to target", mm(gap), "gap"),
      cell("e / e_n / e_p", `${mm(row.e_m, 2)} / ${mm(row.e_n_m, 2)} / ${mm(row.e_p_m, 2)}`, "e"),
      cell("F / F_c", `${num(row.force_cmd_n, "N")} / ${num(row.force_meas_n, "N")}`, "force"),
      cell("θ", deg(row.theta_rad, 2), "theta"),
      cell("Flags", (row.flags || []).join(", ") || "none", "flags"));
    drawAll(rows);
  }

  function drawAll(rows) {
    const ctx = canvas.getContext("2d");
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    ctx.font = "11px system-ui, sans-serif";
    const w = (canvas.width - 12) / 2;
    drawView(ctx, { x0: 2, y0: 2, w, hgt: canvas.height - 4 }, rows, 0, 1, ["x", "y"]);
    drawView(ctx, { x0: w + 10, y0: 2, w, hgt: canvas.height - 4 }, rows, 0, 2, ["x", "z"]);
  }

  function seek(t) {
    wanted = Math.min(tLast, Math.max(tFirst, t));
    scrubber.value = String(wanted);
    show();
  }

  scrubber.addEventListener("input", () => seek(Number(scrubber.value)));
  play.addEventListener("click", () => {
    if (playing) {
      clearInterval(playing);
      playing = null;
      play.textContent = "Play";
      return;
    }
    play.textContent = "Pause";
    playing = setInterval(() => {
      if (wanted >= tLast) play.click();
      else seek(wanted + PLAY_STEP_S);
    }, PLAY_STEP_S * 1000);
  });
  seek(tFirst);
  return { element, seek, destroy: () => clearInterval(playing) };
}
