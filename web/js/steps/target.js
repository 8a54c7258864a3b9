// Step 4, target: a 10-20 position (F3 by default), Beam F3, or a manual nudge of a target
// with the arrow keys in 1 mm steps along the head's axes; saved targets to reuse.

import * as api from "../api.js";
import { field, fill, h, table } from "../dom.js";
import { mm, point, shortWhen, when } from "../format.js";
import { action, badge, newest, note, Refusal, run, slot } from "../ui.js";
import { MEASURES, measuresText } from "./subject.js";

/** The server's 10-20 names (GET /api/v1/ten-twenty), fetched once per page load. */
let tenTwentyNames = null;
function tenTwenty() {
  if (!tenTwentyNames) tenTwentyNames = api.get("/ten-twenty").catch((error) => { tenTwentyNames = null; throw error; });
  return tenTwentyNames;
}
const STEP_MM = 1;
/** Arrow key -> (head axis index, sign): x anterior, y toward the left ear (CTF axes). */
const ARROWS = { ArrowUp: [0, 1], ArrowDown: [0, -1], ArrowLeft: [1, 1], ArrowRight: [1, -1] };

/** When a target was made, short (the full stamp on hover). */
function made(iso) {
  return h("span", { class: "nowrap", title: when(iso) }, shortWhen(iso));
}

function targetLine(t) {
  return `Target ${t.id}: ${t.label} (${t.method})`;
}

function offsetWords(offset) {
  const [x, y] = offset;
  const parts = [];
  if (x) parts.push(`${Math.abs(x)} mm ${x > 0 ? "anterior" : "posterior"}`);
  if (y) parts.push(`${Math.abs(y)} mm ${y > 0 ? "left" : "right"}`);
  return parts.length ? parts.join(", ") : "no offset";
}

export const targetStep = {
  key: "target",
  title: "Target",
  done: (s) => Boolean(s.target && s.target.confirmed),
  summary: (s) => (s.target ? targetLine(s.target) : "F3, another 10-20 position, Beam F3 or manual"),

  mount(body, { wf }) {
    const { registration, subject } = wf.state;
    if (!registration) {
      fill(body, note("Register the head first.", "warn"));
      return undefined;
    }
    const current = h("div", { "data-testid": "target-current" });
    const listSlot = slot();
    const list = h("div", { "data-testid": "target-list" });
    const makeSlot = slot();

    async function make(body_) {
      const target = await api.post("/targets", { registration_id: registration.id, ...body_ });
      wf.set({ target });
      offset = [0, 0];
      showCurrent();
      refresh();
    }

    const fetchTargets = newest(() => run(listSlot, "List targets",
      () => api.get("/targets", { registration_id: registration.id })));
    async function refresh() {
      const all = await fetchTargets();
      if (!all) return;
      const chosen = wf.state.target;
      fill(list, all.length === 0 ? h("p", {}, "No targets on this registration yet.") : table(
        ["Id", "Label", "Method", "Made", "TRE", ""],
        all.slice(0, 12).map((t) => [String(t.id), t.label, t.method, made(t.created_at), mm(t.predicted_tre_m, 2),
          t.confirmed
            ? h("button", { type: "button", class: chosen && chosen.id === t.id ? "primary" : "",
              onclick: () => { wf.set({ target: t }); offset = [0, 0]; showCurrent(); refresh(); } },
            chosen && chosen.id === t.id ? "Chosen" : "Use")
            : action("Confirm", listSlot, async () => { await api.post(`/targets/${t.id}/confirm`); refresh(); })]),
        { class: "compact" }));
    }

    // ---- 10-20 (the names and what each is come from the server) and Beam F3
    const position = h("select", { "data-testid": "position", disabled: true }, h("option", {}, "loading…"));
    const positionWhat = h("p", { class: "hint", "data-testid": "position-what" });
    let described = {};
    const describe = () => {
      const p = described[position.value];
      fill(positionWhat, p ? `${p.name}: ${p.what}. On the fitted head: ${p.construction}.` : "");
    };
    position.addEventListener("change", describe);
    const tenTwentySlot = slot();
    run(tenTwentySlot, "List the 10-20 positions", tenTwenty).then((list) => {
      if (!list) return;
      described = Object.fromEntries(list.positions.map((p) => [p.name, p]));
      fill(position, list.positions.map((p) => h("option", { value: p.name, selected: p.name === list.default }, p.name)));
      position.disabled = false;
      describe();
    });
    const tenTwentyButton = action("Compute 10-20 target", makeSlot,
      () => make({ method: "10-20", position: position.value }), { class: "primary", "data-testid": "make-1020" });
    const taped = MEASURES.every(([key]) => key in (subject.head_measurements || {}));
    const beam = action("Beam F3", makeSlot, () => make({ method: "beam-f3", tape_measures: true }),
      { "data-testid": "make-beam" });

    // ---- manual nudge
    let offset = [0, 0];
    const pad = h("div", { class: "nudge", tabindex: "0", "data-testid": "nudge-pad",
      "aria-label": "Nudge the target with the arrow keys" });
    const nudgeSlot = slot();
    function nudgedPoint() {
      const T = wf.state.target.T_marker_target;
      const R = registration.T_marker_head;
      return [0, 1, 2].map((row) => T[row][3] + (R[row][0] * offset[0] + R[row][1] * offset[1]) / 1000);
    }
    function showPad() {
      const target = wf.state.target;
      fill(pad, target
        ? [h("strong", {}, "Nudge: click here, then arrow keys (1 mm along the head's axes)"),
          h("div", {}, `↑ anterior, ↓ posterior, ← left, → right; now ${offsetWords(offset)}`),
          h("div", { "data-testid": "nudged-point" }, `New point ${point(nudgedPoint())} (head-marker frame), projected onto the head`)]
        : "Choose or make a target to nudge it.");
    }
    pad.addEventListener("keydown", (event) => {
      const arrow = ARROWS[event.key];
      if (!arrow || !wf.state.target) return;
      event.preventDefault();
      offset = offset.map((v, i) => (i === arrow[0] ? v + arrow[1] * STEP_MM : v));
      showPad();
    });
    const saveNudge = action("Save the nudged target", nudgeSlot, async () => {
      if (!offset[0] && !offset[1]) throw new Refusal("no offset yet: use the arrow keys on the pad first");
      const base = wf.state.target;
      await make({ method: "manual", point: nudgedPoint(), project: true,
        label: `${base.label} ${offsetWords(offset)}`.slice(0, 64) });
    }, { "data-testid": "save-nudge" });

    function showCurrent() {
      const t = wf.state.target;
      fill(current, t ? h("div", { class: "result" },
        h("p", {}, targetLine(t), " ", t.confirmed ? badge("confirmed", "ok") : badge("not confirmed", "warn")),
        h("p", {}, `Point ${point(t.T_marker_target.slice(0, 3).map((r) => r[3]))} in the head-marker frame; predicted TRE ${mm(t.predicted_tre_m, 2)}`))
        : note("No target chosen yet.", "info"));
      showPad();
    }

    fill(body,
      h("div", { class: "two" },
        h("section", {},
          h("h3", {}, "Make a target"),
          h("div", { class: "row" }, field("10-20 position", position), tenTwentyButton),
          positionWhat, tenTwentySlot,
          h("div", { class: "row" }, beam,
            h("span", { class: "hint" }, taped ? `from the tape measures: ${measuresText(subject.head_measurements)}`
              : "the subject has not all three tape measures: measured on the fitted head")),
          makeSlot, current, pad, saveNudge, nudgeSlot),
        h("section", {}, h("h3", {}, "Saved targets"), listSlot, list)));
    showCurrent();
    refresh();
    return undefined;
  },
};
