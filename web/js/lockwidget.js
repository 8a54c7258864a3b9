// Who holds the control lock, with take / release (and take over, for administrators).

import { fill, h } from "./dom.js";
import { sec } from "./format.js";
import { action, note, slot } from "./ui.js";

function holderText(control) {
  const lock = control.status && control.status.lock;
  if (!lock) return "Control lock: unknown (no answer yet)";
  if (!lock.held) return "Control lock: free (nobody may start motion)";
  const mine = control.holding ? " (you)" : "";
  const stale = lock.heartbeat_fresh ? "" : " (stale: no new motion may start)";
  return `Control lock: held by ${lock.holder.name}${mine} for ${sec(lock.held_for_s, 0)}, `
    + `heartbeat ${sec(lock.heartbeat_age_s, 2)} ago${stale}`;
}

function statusText(control) {
  const text = holderText(control);
  return control.error ? `${text} (last known: the console does not answer now)` : text;
}

export function lockWidget(control) {
  const text = h("span", { "data-testid": "lock-holder" });
  const buttons = h("span", { class: "lock-buttons" });
  const lockNote = h("div");
  const where = slot();
  const element = h("div", { class: "lock", "data-testid": "lock" }, text, buttons, lockNote, where);

  function renderButtons() {
    const lock = control.status && control.status.lock;
    let button = null;
    if (!control.canMove || !lock) button = null;
    else if (control.holding) button = action("Release control", where, () => control.release(), { class: "quiet" });
    else if (lock.held && control.me.role === "admin") {
      button = action("Take over control", where, () => control.take(true), { class: "warn" });
    } else if (!lock.held) {
      button = action("Take control", where, () => control.take(), { class: "primary", "data-testid": "take-lock" });
    }
    fill(buttons, button);
    fill(lockNote, control.lockNote ? note(control.lockNote, "warn") : null);
  }

  let shown = "";
  function update() {
    text.textContent = statusText(control);
    const lock = control.status && control.status.lock;
    // the buttons change only with the holder: a click must not land on a replaced button
    const key = JSON.stringify([Boolean(lock), lock && lock.held, lock && lock.holder, control.holding, control.lockNote]);
    if (key !== shown) {
      shown = key;
      renderButtons();
    }
  }
  const off = control.on(update);
  update();
  return { element, destroy: off };
}
