// Steps 5 and 6: the plan preview (duration, clearance from the keep-out sphere, the path in
// the 3D view) and the operator's explicit confirmation of that plan.

import * as api from "../api.js";
import { fill, h } from "../dom.js";
import { mm, point, sec } from "../format.js";
import { action, badge, doneMark, note, run, slot } from "../ui.js";
import { usable } from "./calibration.js";

/** What is still missing before a plan, in words. */
function missing(s) {
  const out = [];
  if (!s.subject) out.push("a subject");
  if (!usable(s.calibration)) out.push("an accepted, unexpired calibration");
  if (!s.registration) out.push("a registration");
  if (!s.target || !s.target.confirmed) out.push("a confirmed target");
  return out;
}

function choiceOf(s) {
  return { calibration_id: s.calibration.id, registration_id: s.registration.id, target_id: s.target.id };
}

/** The stored session for the chosen records: the workflow's own (changed if needed) or a new one. */
async function sessionFor(wf) {
  const s = wf.state;
  const choice = choiceOf(s);
  if (s.session) {
    const stored = await api.get(`/sessions/${s.session.id}`);
    if (!stored.ended_at && !stored.interrupted) {
      const same = Object.entries(choice).every(([key, value]) => stored[key] === value);
      return same ? stored : api.patch(`/sessions/${stored.id}`, choice); // 409 while on the robot
    }
  }
  return api.post("/sessions", { subject_id: s.subject.id, ...choice });
}

/** True when the worker still holds this preview for this session (not confirmed, not stale). */
function previewCurrent(s, control) {
  const worker = control.workerSession;
  return Boolean(s.preview && s.session && control.activeSession === s.session.id
    && worker && worker.state === "planned" && worker.plan_id === s.preview.plan_id);
}

/** A clearance within this of zero [m] is on the sphere's surface (half the 0.1 mm shown). */
const SURFACE_M = 5e-5;

/**
 * The plan's clearance in words. `clearance_m` is the closest the path comes to the keep-out
 * sphere in phases 1 and 2 (control/worker.py plan_preview); phase 2 moves on the sphere's
 * surface by construction (control/trajectory.py), so for an approach it is 0 mm: the words
 * say that, and that phase 3 then goes inside, to the scalp.
 */
function clearanceText(clearance) {
  if (clearance === null) return "none: this plan starts in contact (phase 4 only)";
  if (Math.abs(clearance) < SURFACE_M) return "0 mm: on its surface, by design";
  return clearance < 0 ? `${mm(-clearance)} INSIDE it before phase 3` : `${mm(clearance)} outside it`;
}

function previewView(preview) {
  const clearance = preview.clearance_m;
  const inside = clearance !== null && clearance <= -SURFACE_M;
  const radius = mm(preview.sphere_radius, 0);
  return h("div", { class: "result", "data-testid": "plan-preview" },
    h("div", { class: "figures" },
      h("div", {}, h("span", { class: "label" }, "Plan"), h("strong", { "data-testid": "plan-id" }, `plan ${preview.plan_id}`)),
      h("div", {}, h("span", { class: "label" }, "Duration"), h("strong", { "data-testid": "plan-duration" }, sec(preview.duration_s, 1))),
      h("div", { class: "wide" }, h("span", { class: "label" }, "Closest to the keep-out sphere, phases 1–2"),
        h("strong", { "data-testid": "plan-clearance", class: inside ? "bad-text" : "" }, clearanceText(clearance)))),
    inside ? note("The path enters the keep-out sphere before the final approach: do not confirm; plan again.", "bad") : null,
    h("p", { "data-testid": "plan-phases" }, clearance === null
      ? "Phase 4 only: back off a few millimetres, zero the force sensor, return to the head."
      : `The keep-out sphere (radius ${radius}) encloses the head with a margin. Phase 1 brings the coil `
        + "straight to its surface (at most 50 mm/s within 50 mm of it), phase 2 moves along the surface "
        + "to above the target, phase 3 goes in along the line to the sphere's centre through the target "
        + "at the final speed (at most 10 mm/s) until the coil touches the scalp, phase 4 zeroes the force sensor."),
    h("p", {}, `From ${point(preview.start)} to the target ${point(preview.target)} (robot base). `
      + "The 4-phase path is drawn in the 3D view."));
}

export const planStep = {
  key: "plan",
  title: "Plan preview",
  done: (s) => Boolean(s.preview),
  summary: (s) => (s.preview ? `plan ${s.preview.plan_id}: ${sec(s.preview.duration_s)}` : "preview the approach"),

  mount(body, { wf, ctx }) {
    const lacking = missing(wf.state);
    if (lacking.length) {
      fill(body, note(`Before a plan: ${lacking.join(", ")}.`, "warn"));
      return undefined;
    }
    const where = slot();
    const inContact = h("input", { type: "checkbox" });
    const preview = h("div");
    const plan = action("Plan the approach", where, async () => {
      const session = await sessionFor(wf);
      wf.set({ session });
      const made = await api.request("POST", `/sessions/${session.id}/plan`,
        { body: { start_in_contact: inContact.checked } });
      wf.set({ preview: made });
      fill(preview, previewView(made));
      await ctx.control.poll();
    }, { class: "primary", "data-testid": "plan" });
    fill(body,
      h("p", {}, "Plans from the robot's present pose to the target; nothing moves until you confirm."),
      h("details", {}, h("summary", {}, "Advanced"),
        h("label", { class: "check" }, inContact, "The coil already rests on the head: begin at phase 4 (zeroing)")),
      plan, where, preview);
    if (wf.state.preview) fill(preview, previewView(wf.state.preview));
    return undefined;
  },
};

export const confirmStep = {
  key: "confirm",
  title: "Confirm",
  done: (s) => Boolean(s.session && s.session.started_at),
  summary: (s) => (s.session && s.session.started_at ? `session ${s.session.id} started` : "confirm the previewed plan"),

  mount(body, { wf, ctx }) {
    const where = slot();
    const state = h("div");
    const button = h("button", { type: "button", class: "confirm", "data-testid": "confirm" });
    button.addEventListener("click", async () => {
      const { session, preview } = wf.state;
      await run(where, "Confirm approach", async () => {
        await api.post(`/sessions/${session.id}/confirm`, { plan_id: preview.plan_id });
        wf.set({ session: await api.get(`/sessions/${session.id}`) });
        await ctx.control.poll();
      }, button);
    });
    const cancel = action("Reject this preview", where, async () => {
      await api.post(`/sessions/${wf.state.session.id}/cancel`);
      wf.set({ preview: null });
      await ctx.control.poll();
    }, { class: "quiet" });

    function render(control) {
      const s = wf.state;
      const current = previewCurrent(s, control);
      button.disabled = !current || !control.holding;
      button.textContent = s.preview ? `Confirm approach: plan ${s.preview.plan_id}` : "Confirm approach";
      const worker = control.workerSession;
      fill(state,
        h("ul", { class: "checklist" },
          ["subject", "calibration", "registration", "target"].map((key) =>
            h("li", {}, doneMark(Boolean(s[key])), ` ${key}`)),
          h("li", {}, doneMark(current), current ? ` plan ${s.preview.plan_id}, ${sec(s.preview.duration_s)}, keep-out sphere: ${clearanceText(s.preview.clearance_m)}`
            : ` plan: ${s.preview ? `the preview is no longer current (worker state ${worker ? worker.state : "unknown"}): plan again` : "none yet"}`)),
        control.holding ? null : note("Take control first: only the lock holder can start motion.", "warn"),
        current ? h("p", {}, badge("The robot moves when you confirm", "warn"),
          " Check the path in the 3D view, the subject is seated, the headband marker is seen.") : null);
    }
    const off = ctx.control.on(render);
    fill(body, state, h("div", { class: "row" }, button, cancel), where);
    render(ctx.control);
    return off;
  },
};
