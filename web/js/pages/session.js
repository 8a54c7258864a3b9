// The session workflow as guided steps, each marked done or missing: subject, calibration,
// registration, target, plan preview, confirm, live & finish; the 3D view beside them.

import * as api from "../api.js";
import { fill, h } from "../dom.js";
import { lockWidget } from "../lockwidget.js";
import { calibrationStep } from "../steps/calibration.js";
import { liveStep } from "../steps/liveview.js";
import { confirmStep, planStep } from "../steps/plan.js";
import { registrationStep } from "../steps/registration.js";
import { subjectStep } from "../steps/subject.js";
import { targetStep } from "../steps/target.js";
import { view3d } from "../view3d.js";
import { doneMark, note } from "../ui.js";

const STEPS = [subjectStep, calibrationStep, registrationStep, targetStep, planStep, confirmStep, liveStep];

/** The step to open: the live view once the session started, else the first one not done. */
function firstOpen(state) {
  if (state.session && state.session.started_at) return "live";
  const open = STEPS.find((step) => !step.done(state));
  return open ? open.key : "live";
}

export function mountSession(page, ctx) {
  const wf = ctx.workflow;
  const lock = lockWidget(ctx.control);
  const view = view3d();
  const stepper = h("ol", { class: "steps", "data-testid": "steps" });
  const title = h("h2");
  const body = h("div", { class: "step-body" });
  const next = h("div", { class: "step-next" });
  const side = h("div", { class: "side-extra" });
  const backend = h("div");
  let current = null;
  let cleanup = null;

  function renderStepper() {
    const state = wf.state;
    fill(stepper, STEPS.map((step, i) => h("li", {
      class: `${step.key === current ? "current" : ""} ${step.done(state) ? "done" : ""}`,
      "data-step": step.key,
      tabindex: "0",
      role: "button",
      onclick: () => open(step.key),
      onkeydown: (event) => { if (event.key === "Enter") open(step.key); },
    }, h("span", { class: "n" }, String(i + 1)), h("span", { class: "t" }, step.title), doneMark(step.done(state)),
    h("span", { class: "s" }, step.summary(state)))));
    const index = STEPS.findIndex((step) => step.key === current);
    const following = STEPS[index + 1];
    fill(next, following && STEPS[index].done(state)
      ? h("button", { type: "button", class: "primary", "data-testid": "next-step", onclick: () => open(following.key) },
        `Next: ${following.title} →`)
      : null);
  }

  function open(key) {
    if (cleanup) cleanup();
    cleanup = null;
    current = key;
    const step = STEPS.find((s) => s.key === key);
    title.textContent = step.title;
    fill(body);
    fill(side);
    cleanup = step.mount(body, { wf, ctx, side, goTo: open }) || null;
    renderStepper();
  }

  const offWorkflow = wf.on((state) => {
    if (state.session && state.session.started_at && current === "confirm") open("live");
    else renderStepper();
  });

  fill(page,
    h("div", { class: "page-head" }, h("h1", {}, "Session"), lock.element),
    stepper,
    h("div", { class: "columns" },
      h("section", { class: "card step" }, title, backend, body, next),
      h("aside", { class: "card side" }, h("h3", {}, "3D view"), view.element, side)));

  /** A session on the robot that this tab did not start (another tab, a new login) is shown. */
  async function adoptActive() {
    await ctx.control.poll();
    const active = ctx.control.activeSession;
    if (active === null || (wf.state.session && wf.state.session.id === active)) return;
    const session = await api.get(`/sessions/${active}`);
    const record = (path, id) => (id === null ? Promise.resolve(null) : api.get(`${path}/${id}`));
    const [subject, calibration, registration, target] = await Promise.all([
      record("/subjects", session.subject_id), record("/calibrations", session.calibration_id),
      record("/registrations", session.registration_id), record("/targets", session.target_id)]);
    wf.set({ subject, calibration, registration, target, session });
    fill(backend, note(`Session ${active} is on the robot: shown here with its records.`, "info"));
  }

  // The calibration's defaults depend on the robot (twin or a UR): ask once, then open.
  Promise.all([
    api.request("GET", "/health", { auth: false }).then((health) => { ctx.robotBackend = health.robot; }),
    adoptActive(),
  ]).catch((error) => {
    fill(backend, note(`Could not read the console's state: ${error.detail || error.message}`, "warn"));
  }).finally(() => {
    if (current === null) open(firstOpen(wf.state));
  });

  return () => {
    if (cleanup) cleanup();
    offWorkflow();
    lock.destroy();
    view.destroy();
  };
}
