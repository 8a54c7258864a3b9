// Step 3, registration: digitize each landmark with the stylus (each point's spread shown),
// a few scalp points, then fit the head: FRE and the predicted TRE with a verdict.

import * as api from "../api.js";
import { field, fill, h, table } from "../dom.js";
import { mm, point, shortWhen, when } from "../format.js";
import { action, badge, newest, note, run, slot } from "../ui.js";

const REQUIRED = ["nasion", "lpa", "rpa", "forehead"];
const OPTIONAL = ["inion", "vertex"];
const LABELS = { nasion: "Nasion", lpa: "Left preauricular (LPA)", rpa: "Right preauricular (RPA)",
  forehead: "Forehead", inion: "Inion", vertex: "Vertex" };

/** The registration verdict thresholds on the larger of FRE and predicted TRE [mm]. */
const GOOD_MM = 2;
const FAIR_MM = 4;

/** {kind, words} for a registration: ok ≤ 2 mm, warn ≤ 4 mm, bad above. */
function verdict(registration) {
  const worst = Math.max(registration.fre_m || 0, registration.predicted_tre_m || 0) * 1e3;
  if (worst <= GOOD_MM) return { kind: "ok", words: `good (≤ ${GOOD_MM} mm)` };
  if (worst <= FAIR_MM) return { kind: "warn", words: `fair (≤ ${FAIR_MM} mm): check the landmarks` };
  return { kind: "bad", words: `poor (> ${FAIR_MM} mm): digitize again` };
}

function registrationView(r) {
  const v = verdict(r);
  return h("div", { class: "result", "data-testid": "registration-result" },
    h("p", {}, `Registration ${r.id} (${r.method}, ${when(r.created_at)})`),
    h("div", { class: "figures" },
      h("div", {}, h("span", { class: "label" }, "FRE (fit RMS)"), h("strong", { "data-testid": "fre" }, mm(r.fre_m, 2))),
      h("div", {}, h("span", { class: "label" }, "Predicted TRE at F3"), h("strong", { "data-testid": "tre" }, mm(r.predicted_tre_m, 2))),
      h("div", {}, h("span", { class: "label" }, "Verdict"), badge(v.words, v.kind, { "data-testid": "registration-verdict" }))),
    h("p", { class: "hint" }, `Verdict on the larger of FRE and predicted TRE: good ≤ ${GOOD_MM} mm, fair ≤ ${FAIR_MM} mm, poor above. FLE assumed ${mm(r.fle_m, 2)}.`));
}

export const registrationStep = {
  key: "registration",
  title: "Registration",
  done: (s) => Boolean(s.registration),
  summary: (s) => (s.registration
    ? `Registration ${s.registration.id}: FRE ${mm(s.registration.fre_m, 2)}, TRE ${mm(s.registration.predicted_tre_m, 2)}`
    : "digitize the landmarks and fit the head"),

  mount(body, { wf }) {
    const points = h("div", { "data-testid": "digitized" });
    const digitizeSlot = slot();

    function render() {
      const { digitized, scalp } = wf.state;
      const rows = [...REQUIRED, ...OPTIONAL].map((name) => {
        const read = digitized[name];
        return [
          h("button", { type: "button", class: read ? "" : REQUIRED.includes(name) ? "primary" : "",
            "data-testid": `digitize-${name}`, onclick: (e) => digitize(name, e.currentTarget) },
          read ? `Again: ${name}` : `Digitize ${name}`),
          `${LABELS[name]}${REQUIRED.includes(name) ? "" : " (optional)"}`,
          read ? point(read.position_marker) : badge(REQUIRED.includes(name) ? "missing" : "not taken", REQUIRED.includes(name) ? "bad" : "off"),
          read ? mm(read.spread_m, 2) : "—",
        ];
      });
      scalp.forEach((read, i) => rows.push([
        h("button", { type: "button", class: "quiet", onclick: () => wf.set({ scalp: wf.state.scalp.filter((_, j) => j !== i) }) }, "Remove"),
        `Scalp point ${i + 1}`, point(read.position_marker), mm(read.spread_m, 2)]));
      fill(points, table(["", "Point", "Position (head-marker frame)", "Spread"], rows, { class: "compact" }),
        h("button", { type: "button", "data-testid": "digitize-scalp", onclick: (e) => digitize("scalp", e.currentTarget) },
          "Digitize a scalp point"),
        h("span", { class: "hint" }, ` ${scalp.length} scalp points (the ellipsoid fit wants a few spread over the head)`));
    }

    function digitize(name, button) {
      return run(digitizeSlot, `Digitize ${name}`, async () => {
        const read = await api.post("/registrations/digitize", { point: name });
        if (name === "scalp") wf.set({ scalp: [...wf.state.scalp, read] });
        else wf.set({ digitized: { ...wf.state.digitized, [name]: read } });
      }, button);
    }

    const method = h("select", { "data-testid": "head-model" },
      ["ellipsoid", "sphere", "ear-midpoint"].map((m) => h("option", { value: m }, m)));
    const fle = h("input", { type: "number", step: "any", value: "0.5", "aria-label": "FLE [mm]" });
    const result = h("div");
    const computeSlot = slot();
    const compute = action("Compute registration", computeSlot, async () => {
      const { digitized, scalp, subject } = wf.state;
      const landmarks = {};
      for (const [name, read] of Object.entries(digitized)) landmarks[name] = read.position_marker;
      const registration = await api.post("/registrations", {
        subject_id: subject.id, landmarks, method: method.value, fle_m: Number(fle.value) / 1000,
        scalp_points: scalp.map((read) => read.position_marker),
      });
      wf.set({ registration });
      fill(result, registrationView(registration));
      listPrevious();
    }, { class: "primary", "data-testid": "compute-registration" });

    const previous = h("div");
    const previousSlot = slot();
    const fetchPrevious = newest(() => run(previousSlot, "List registrations",
      () => api.get("/registrations", { subject_id: wf.state.subject.id })));
    async function listPrevious() {
      const all = await fetchPrevious();
      if (!all) return;
      const chosen = wf.state.registration;
      fill(previous, all.length === 0 ? h("p", {}, "None for this subject yet.") : table(
        ["Id", "Made", "FRE", "TRE at F3", ""],
        all.slice(0, 8).map((r) => [String(r.id), h("span", { class: "nowrap", title: when(r.created_at) }, shortWhen(r.created_at)), mm(r.fre_m, 2), mm(r.predicted_tre_m, 2),
          h("button", { type: "button", class: chosen && chosen.id === r.id ? "primary" : "",
            onclick: () => { wf.set({ registration: r }); fill(result, registrationView(r)); listPrevious(); } },
          chosen && chosen.id === r.id ? "Chosen" : "Use")]), { class: "compact" }));
    }

    if (!wf.state.subject) {
      fill(body, note("Choose the subject first.", "warn"));
      return undefined;
    }
    const off = wf.on(render);
    fill(body,
      h("p", { class: "hint" }, "Hold the stylus still on each point, then press its button: the worker reads 10 tracker frames."),
      points, digitizeSlot,
      h("div", { class: "row" }, field("Head model", method), field("FLE [mm]", fle, "stylus localisation error, RMS"), compute),
      computeSlot, result,
      h("h3", {}, "Or reuse a registration of this subject"), previousSlot, previous);
    render();
    if (wf.state.registration) fill(result, registrationView(wf.state.registration));
    listPrevious();
    return off;
  },
};
