// Step 2, calibration (camera -> robot base): the robot-driven multi-pose run with its
// progress and per-pose residuals, the paper's single sample, or an accepted one reused.

import * as api from "../api.js";
import { field, fill, h, table } from "../dom.js";
import { num, when } from "../format.js";
import { action, badge, newest, note, run, slot } from "../ui.js";

const RUN_POLL_MS = 500;
const FINAL = new Set(["done", "failed", "cancelled"]);
/** The run's parameters: API defaults, and on the twin a shell reachable from its start pose. */
const DEFAULTS = { poses: 15, distance_mm: 300, speed_mmps: 50, seed: 0 };
const TWIN_DEFAULTS = { poses: 8, distance_mm: 200, speed_mmps: 100, seed: 1 };

/** Usable for a session: accepted and not expired. */
export function usable(calibration, now = new Date()) {
  return Boolean(calibration && calibration.status === "accepted"
    && (!calibration.valid_until || new Date(calibration.valid_until) > now));
}

function residualsView(calibration) {
  const r = calibration.residuals || {};
  if (!Array.isArray(r.residuals_mm)) {
    return note(r.note || r.source || "No residuals for this method.", "info");
  }
  const verdict = r.verdict || { accepted: true, reasons: [] };
  return h("div", { "data-testid": "calibration-residuals" },
    h("p", {}, `RMS ${num(r.rms_mm, "mm", 2)}, ${num(r.rms_deg, "°", 2)} over ${r.residuals_mm.length} poses; `,
      verdict.accepted ? badge("within the acceptance bounds", "ok")
        : badge(`outside the bounds: ${verdict.reasons.join("; ")}`, "bad"),
      r.skipped && r.skipped.length ? ` (${r.skipped.length} poses skipped)` : ""),
    table(["Pose", "Position residual", "Angle residual", "Outlier"],
      r.residuals_mm.map((value, i) => [String(i + 1), num(value, "mm", 2), num(r.residuals_deg[i], "°", 2),
        r.outliers && r.outliers[i] ? badge("outlier", "warn") : "no"]), { class: "compact" }));
}

function calibrationLine(c) {
  const valid = c.valid_until ? `, valid until ${when(c.valid_until)}` : "";
  return `Calibration ${c.id}: ${c.method}, ${c.status}${valid}`;
}

export const calibrationStep = {
  key: "calibration",
  title: "Calibration",
  done: (s) => usable(s.calibration),
  summary: (s) => (s.calibration ? calibrationLine(s.calibration) : "calibrate, or reuse an accepted one"),

  mount(body, { wf, ctx }) {
    const twin = ctx.robotBackend === "twin";
    const defaults = twin ? TWIN_DEFAULTS : DEFAULTS;
    let timer = null;

    // ---- the calibration just made or chosen, with accept / reject
    const made = h("div", { "data-testid": "calibration-made" });
    const madeSlot = slot();
    const hours = h("input", { type: "number", step: "any", value: "24", "aria-label": "Valid for [h]" });
    function showMade(calibration) {
      if (!calibration) {
        fill(made);
        return;
      }
      const pending = calibration.status === "pending";
      fill(made, h("h3", {}, calibrationLine(calibration)), residualsView(calibration),
        pending ? h("div", { class: "row" },
          field("Valid for [h]", hours),
          action("Accept", madeSlot, async () => {
            const accepted = await api.post(`/calibrations/${calibration.id}/accept`, { valid_hours: Number(hours.value) });
            showMade(accepted);
            wf.set({ calibration: accepted });
            listRecent();
          }, { class: "primary", "data-testid": "accept-calibration" }),
          action("Reject", madeSlot, async () => {
            showMade(await api.post(`/calibrations/${calibration.id}/reject`));
            listRecent();
          }, { class: "warn" })) : null,
        madeSlot);
    }

    // ---- robot-driven multi-pose run
    const nobody = h("input", { type: "checkbox", "data-testid": "no-subject" });
    const poses = h("input", { type: "number", value: String(defaults.poses), "data-testid": "cal-poses" });
    const distance = h("input", { type: "number", step: "any", value: String(defaults.distance_mm), "data-testid": "cal-distance" });
    const speed = h("input", { type: "number", step: "any", value: String(defaults.speed_mmps), "data-testid": "cal-speed" });
    const seed = h("input", { type: "number", value: String(defaults.seed), "data-testid": "cal-seed" });
    const progress = h("div", { class: "progress", "data-testid": "calibration-progress" });
    const runSlot = slot();

    function showRun(view) {
      const share = view.pose_count ? Math.min(1, (view.samples_taken + view.skipped) / view.pose_count) : 0;
      const failed = view.stage === "failed" || view.stage === "cancelled" || view.error;
      fill(progress,
        h("div", { class: "bar" }, h("div", { class: `used ${failed ? "bad" : "ok"}`, style: `width: ${(share * 100).toFixed(0)}%` })),
        h("p", { "data-stage": view.stage },
          `Run ${view.run_id}: ${view.stage}, pose ${Math.min(view.pose_index + 1, view.pose_count)} of ${view.pose_count}; `
          + `${view.samples_taken} sampled, ${view.skipped} skipped`, view.message ? ` (${view.message})` : ""),
        view.cause ? note(`Stopped: ${view.cause}`, "bad") : null,
        view.error ? note(view.error, "bad") : null,
        view.stage === "done" && view.calibration_id === null && !view.error ? note("Solving AX = ZB…", "info") : null);
    }

    async function follow(runId) {
      clearTimeout(timer);
      const view = await run(runSlot, "Calibration progress", () => api.get(`/calibrations/runs/${runId}`));
      if (!view) return;
      showRun(view);
      if (view.calibration_id !== null) {
        wf.set({ run: null });
        showMade(await api.get(`/calibrations/${view.calibration_id}`));
        listRecent();
      } else if (!(FINAL.has(view.stage) && (view.error || view.stage !== "done"))) {
        timer = setTimeout(() => follow(runId), RUN_POLL_MS);
      } else {
        wf.set({ run: null });
      }
    }

    const start = action("Start calibration run", runSlot, async () => {
      const view = await api.post("/calibrations/multi-pose", {
        no_subject_confirmed: nobody.checked,
        poses: Number(poses.value),
        distance_m: Number(distance.value) / 1000,
        speed_mps: Number(speed.value) / 1000,
        seed: Number(seed.value),
      });
      wf.set({ run: { run_id: view.run_id } });
      showRun(view);
      follow(view.run_id);
    }, { class: "primary", "data-testid": "start-calibration" });

    // ---- single sample
    const sampleSlot = slot();
    const sample = action("Take a single sample", sampleSlot, async () => {
      showMade(await api.post("/calibrations/single-sample"));
      listRecent();
    }, { "data-testid": "single-sample" });

    // ---- recent calibrations: reuse an accepted one, or decide on a pending one
    const recent = h("div", { "data-testid": "calibration-list" });
    const recentSlot = slot();
    const fetchRecent = newest(() => run(recentSlot, "List calibrations", () => api.get("/calibrations")));
    async function listRecent() {
      const all = await fetchRecent();
      if (!all) return;
      const shown = all.filter((c) => c.status === "accepted" || c.status === "pending").slice(0, 8);
      const chosen = wf.state.calibration;
      fill(recent, shown.length === 0 ? h("p", {}, "None accepted or pending.") : table(
        ["Id", "Method", "Status", "Valid until", "RMS", ""],
        shown.map((c) => [String(c.id), c.method, c.status, when(c.valid_until),
          c.residuals && c.residuals.rms_mm !== undefined ? num(c.residuals.rms_mm, "mm", 2) : "—",
          usable(c) ? h("button", { type: "button", class: chosen && chosen.id === c.id ? "primary" : "",
            onclick: () => { wf.set({ calibration: c }); showMade(c); listRecent(); } },
          chosen && chosen.id === c.id ? "Chosen" : "Use")
            : c.status === "pending" ? h("button", { type: "button", onclick: () => showMade(c) }, "Review") : "expired"]),
        { class: "compact" }));
    }

    const lockHint = h("p", { class: "hint" });
    const offControl = ctx.control.on((control) => {
      lockHint.textContent = control.holding ? "" : "Take control first (the run moves the robot).";
    });

    fill(body,
      h("div", { class: "two" },
        h("section", { "data-testid": "multi-pose" },
          h("h3", {}, "Robot-driven multi-pose calibration"),
          h("p", { class: "hint" }, "The robot moves the coil through a shell of poses in front of the tracker and solves AX = ZB."),
          h("label", { class: "check" }, nobody, "No one is in the chair or within reach of the robot"),
          h("details", {}, h("summary", {}, twin ? "Advanced (defaults: a shell the twin reaches from its start pose)" : "Advanced"),
            h("div", { class: "row" },
              field("Poses", poses), field("Distance ahead [mm]", distance),
              field("Speed cap [mm/s]", speed, "≤ 100 mm/s"), field("Seed", seed))),
          start, lockHint, runSlot, progress,
          h("h3", {}, "Or the paper's single sample"),
          h("p", { class: "hint" }, "Robot at rest, coil marker seen: one sample, no residuals (its tracker noise goes into every target)."),
          sample, sampleSlot),
        h("section", {},
          h("h3", {}, "Calibrations"), recentSlot, recent, made)));
    listRecent();
    if (wf.state.calibration) showMade(wf.state.calibration);
    if (wf.state.run) follow(wf.state.run.run_id);
    return () => {
      clearTimeout(timer);
      offControl();
    };
  },
};
