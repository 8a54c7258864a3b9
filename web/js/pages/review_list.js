// Review: past sessions, filtered by subject, date and outcome.

import * as api from "../api.js";
import { field, fill, h, table } from "../dom.js";
import { when } from "../format.js";
import { badge, newest, run, slot } from "../ui.js";

const OUTCOMES = ["completed", "retracted", "aborted", "interrupted"];

function dayStart(value, plusDays = 0) {
  if (!value) return undefined;
  const [y, m, d] = value.split("-").map(Number);
  return new Date(y, m - 1, d + plusDays).toISOString(); // local midnight, as UTC
}

export function mountReviewList(view) {
  const subject = h("select", { "data-testid": "filter-subject" }, h("option", { value: "" }, "any subject"));
  const outcome = h("select", { "data-testid": "filter-outcome" }, h("option", { value: "" }, "any outcome"),
    OUTCOMES.map((o) => h("option", { value: o }, o)));
  const from = h("input", { type: "date", "data-testid": "filter-from" });
  const to = h("input", { type: "date", "data-testid": "filter-to" });
  const where = slot();
  const list = h("div", { "data-testid": "session-list" });
  const codes = new Map();

  const fetchSessions = newest(() => run(where, "List sessions", () => api.get("/sessions", {
    subject_id: subject.value, outcome: outcome.value,
    created_after: dayStart(from.value), created_before: dayStart(to.value, 1),
  })));
  async function refresh() {
    const sessions = await fetchSessions();
    if (!sessions) return;
    fill(list, sessions.length === 0 ? h("p", {}, "No sessions match.") : table(
      ["Session", "Subject", "Created", "Started", "Ended", "State", "Outcome", ""],
      sessions.map((s) => [String(s.id), codes.get(s.subject_id) || `id ${s.subject_id}`, when(s.created_at),
        when(s.started_at), when(s.ended_at), s.state,
        s.outcome ? badge(s.outcome, s.outcome === "completed" ? "ok" : "warn") : "—",
        h("a", { href: `#/review/${s.id}`, "data-testid": `review-${s.id}` }, "Open")])));
  }

  for (const input of [subject, outcome, from, to]) input.addEventListener("change", refresh);
  fill(view, h("h1", {}, "Review"),
    h("section", { class: "card" },
      h("div", { class: "row" }, field("Subject", subject), field("Outcome", outcome),
        field("Created from", from), field("to (inclusive)", to)),
      where, list));
  api.get("/subjects").then((subjects) => {
    for (const s of subjects) {
      codes.set(s.id, s.code);
      subject.append(h("option", { value: String(s.id) }, s.code));
    }
    refresh();
  }, (error) => {
    fill(where, h("div", { class: "error" }, `Subjects could not be listed: ${error.detail}`));
    refresh();
  });
}
