// Step 1, subject: pick one, or create one under a pseudonymous code with the head's tape
// measures (entered in cm, sent in metres).

import * as api from "../api.js";
import { field, fill, h, table } from "../dom.js";
import { num, shortWhen, when } from "../format.js";
import { action, newest, run, slot } from "../ui.js";

/** The tape measures Beam F3 uses: API name, label. */
export const MEASURES = [
  ["nasion_inion_m", "Nasion–inion over the vertex"],
  ["tragus_tragus_m", "Tragus–tragus over the vertex"],
  ["circumference_m", "Head circumference"],
];

/** "NI 36.0 cm, TT 35.0 cm, ..." of a subject's measurements. */
export function measuresText(measurements) {
  const known = MEASURES.filter(([key]) => key in (measurements || {}));
  if (!known.length) return "no tape measures";
  return known.map(([key, label]) => `${label} ${num(measurements[key] * 100, "cm")}`).join(", ");
}

export const subjectStep = {
  key: "subject",
  title: "Subject",
  done: (s) => Boolean(s.subject),
  summary: (s) => (s.subject ? `${s.subject.code} (id ${s.subject.id})` : "pick or create a subject"),

  mount(body, { wf }) {
    const chosen = wf.state.subject;
    const listSlot = slot();
    const list = h("div", { "data-testid": "subject-list" });
    const prefix = h("input", { placeholder: "code starts with…", "aria-label": "Filter by code" });

    const fetchSubjects = newest(() => run(listSlot, "List subjects",
      () => api.get("/subjects", { code_prefix: prefix.value })));
    async function refresh() {
      const subjects = await fetchSubjects();
      if (!subjects) return;
      fill(list, subjects.length === 0 ? h("p", {}, "No subjects yet.") : table(
        ["Code", "Tape measures", "Created", ""],
        subjects.map((s) => [s.code, measuresText(s.head_measurements), h("span", { class: "nowrap", title: when(s.created_at) }, shortWhen(s.created_at)),
          h("button", { type: "button", class: chosen && chosen.id === s.id ? "primary" : "",
            onclick: () => wf.set({ subject: s }) }, chosen && chosen.id === s.id ? "Chosen" : "Use")])));
    }
    prefix.addEventListener("input", refresh);

    const code = h("input", { name: "code", placeholder: "e.g. S-0042", "data-testid": "subject-code" });
    const inputs = MEASURES.map(([key]) =>
      h("input", { name: key, type: "number", step: "any", inputmode: "decimal", "data-testid": `subject-${key}` }));
    const notes = h("textarea", { name: "notes", rows: 2 });
    const createSlot = slot();
    const create = action("Create subject", createSlot, async () => {
      const head_measurements = {};
      MEASURES.forEach(([key], i) => {
        const text = inputs[i].value.trim();
        if (text !== "") head_measurements[key] = Number(text) / 100; // cm -> m
      });
      const subject = await api.post("/subjects", { code: code.value.trim(), head_measurements, notes: notes.value });
      wf.set({ subject });
    }, { class: "primary", "data-testid": "create-subject" });

    fill(body,
      h("div", { class: "two" },
        h("section", {},
          h("h3", {}, "Pick a subject"), field("Filter", prefix), listSlot, list),
        h("section", { "data-testid": "new-subject" },
          h("h3", {}, "New subject"),
          h("p", { class: "hint" }, "A pseudonymous code only: no names, no birth dates."),
          field("Code", code, "letters, digits, - and _; up to 32"),
          MEASURES.map(([, label], i) => field(`${label} [cm]`, inputs[i])),
          h("p", { class: "hint" }, "All three tape measures let Beam F3 use them; otherwise it measures the fitted head."),
          field("Notes", notes),
          create, createSlot)));
    refresh();
  },
};
