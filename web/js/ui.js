// Shared bits of the pages: API errors in words next to the action, busy buttons, badges.

import { ApiError } from "./api.js";
import { fill, h } from "./dom.js";

/** Field names from the API shown as the labels the user saw. */
const FIELD_LABELS = {
  "body.code": "Code",
  "body.head_measurements": "Head measurements",
  "body.notes": "Notes",
  "body.name": "Name",
  "body.password": "Password",
  "body.role": "Role",
  "body.user_id": "User",
  "body.poses": "Poses",
  "body.distance_m": "Distance",
  "body.speed_mps": "Speed",
  "body.seed": "Seed",
  "body.valid_hours": "Valid for",
  "body.fle_m": "FLE",
  "body.point": "Point",
  "body.position": "Position",
};

/** A request the page itself refuses before asking the server (the message says why). */
export class Refusal extends Error {}

/** An API error as an element: what failed, the status, the server's detail, the problems. */
export function errorView(error, action) {
  let status = "";
  if (error instanceof ApiError) status = ` (${error.status ? `HTTP ${error.status}` : "no answer"})`;
  const problems = (error.problems || []).map((p) =>
    h("li", { "data-field": p.field },
      h("code", {}, p.field), FIELD_LABELS[p.field] ? ` (${FIELD_LABELS[p.field]})` : "",
      `: ${p.message}`));
  return h("div", { class: "error", role: "alert" },
    h("strong", {}, `${action} failed`), `${status}: ${error.message}`,
    problems.length ? h("ul", { class: "problems" }, problems) : null);
}

/** A message slot that sits next to a form or button. */
export function slot() {
  return h("div", { class: "slot", "aria-live": "polite" });
}

/**
 * Run `work()` for `action`: the button is disabled meanwhile, the slot cleared, and an
 * error shown in the slot in words. Returns the result, or undefined after an error.
 */
export async function run(where, action, work, button) {
  fill(where);
  if (button) button.disabled = true;
  try {
    return await work();
  } catch (error) {
    fill(where, errorView(error, action));
    if (!(error instanceof ApiError || error instanceof Refusal)) console.error(error); // a bug of the page
    return undefined;
  } finally {
    if (button) button.disabled = false;
  }
}

/**
 * `load` wrapped so that only the newest call's result arrives: an older call still pending
 * when a newer one is made resolves to undefined (a slow answer never overwrites a newer one).
 */
export function newest(load) {
  let count = 0;
  return async (...args) => {
    const mine = ++count;
    const value = await load(...args);
    return mine === count ? value : undefined;
  };
}

/** A button that runs `work` with its errors shown in `where`. */
export function action(label, where, work, props = {}) {
  const button = h("button", { type: "button", ...props }, label);
  button.addEventListener("click", () => run(where, label, () => work(button), button));
  return button;
}

/** A coloured word: kind "ok" | "warn" | "bad" | "off". */
export function badge(text, kind, props = {}) {
  return h("span", { class: `badge ${kind}`, ...props }, text);
}

/** "done" / "missing" marker of a workflow step. */
export function doneMark(done) {
  return badge(done ? "done" : "missing", done ? "ok" : "off");
}

/** A note (not an error). */
export function note(text, kind = "info") {
  return h("div", { class: `note ${kind}` }, text);
}
