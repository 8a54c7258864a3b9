// Administration: users (create, disable, enable), API tokens (the secret shown once, with a
// copy button; revoke), and the audit log, paged, with its hash chain verified.

import * as api from "../api.js";
import { field, fill, h, table } from "../dom.js";
import { when } from "../format.js";
import { action, badge, errorView, newest, note, run, slot } from "../ui.js";

const ROLES = ["operator", "reviewer", "integration", "admin"];
const AUDIT_PAGE = 50;

function usersSection(me, onUsers) {
  const where = slot();
  const list = h("div", { "data-testid": "users" });
  const name = h("input", { "data-testid": "user-name", autocomplete: "off" });
  const role = h("select", { "data-testid": "user-role" }, ROLES.map((r) => h("option", { value: r }, r)));
  const password = h("input", { type: "password", "data-testid": "user-password", autocomplete: "new-password" });
  const formSlot = slot();

  const fetchUsers = newest(() => run(where, "List users", () => api.get("/users")));
  async function refresh() {
    const users = await fetchUsers();
    if (!users) return;
    onUsers(users);
    fill(list, table(["Id", "Name", "Role", "Created", "Status", ""], users.map((u) => [
      String(u.id), u.name, u.role, when(u.created_at),
      u.disabled ? badge("disabled", "bad") : badge("active", "ok"),
      u.id === me.id ? "(you)" : action(u.disabled ? "Enable" : "Disable", where, async () => {
        await api.post(`/users/${u.id}/${u.disabled ? "enable" : "disable"}`);
        refresh();
      }, { class: u.disabled ? "" : "warn" })]), { class: "compact" }));
  }
  const create = action("Create user", formSlot, async () => {
    await api.post("/users", { name: name.value.trim(), role: role.value, password: password.value });
    name.value = "";
    password.value = "";
    refresh();
  }, { class: "primary", "data-testid": "create-user" });
  refresh();
  return h("section", { class: "card" }, h("h2", {}, "Users"), where, list,
    h("h3", {}, "New user"),
    h("div", { class: "row" }, field("Name", name), field("Role", role), field("Password", password, "at least 12 characters")),
    create, formSlot);
}

function tokensSection() {
  const where = slot();
  const list = h("div", { "data-testid": "tokens" });
  const user = h("select", { "data-testid": "token-user" });
  const name = h("input", { "data-testid": "token-name", placeholder: "e.g. hospital-ris" });
  const secret = h("div", { "data-testid": "token-secret" });
  const formSlot = slot();
  let names = new Map();

  const fetchTokens = newest(() => run(where, "List tokens", () => api.get("/tokens")));
  async function refresh() {
    const tokens = await fetchTokens();
    if (!tokens) return;
    fill(list, tokens.length === 0 ? h("p", {}, "No API tokens.") : table(
      ["Id", "User", "Name", "Prefix", "Created", "Last used", "Status", ""],
      tokens.map((t) => [String(t.id), names.get(t.user_id) || `id ${t.user_id}`,
        t.name.startsWith("login-") ? `${t.name} (a login)` : t.name, h("code", {}, t.prefix),
        when(t.created_at), when(t.last_used_at), t.revoked ? badge("revoked", "bad") : badge("valid", "ok"),
        t.revoked ? "" : action("Revoke", where, async () => { await api.del(`/tokens/${t.id}`); refresh(); }, { class: "warn" })]),
      { class: "compact" }));
  }
  const create = action("Create token", formSlot, async () => {
    const made = await api.post("/tokens", { user_id: Number(user.value), name: name.value.trim() });
    const text = h("code", { class: "secret" }, made.secret);
    const copied = h("span");
    fill(secret, note("Copy this token now: it is shown once and the server keeps only its hash.", "warn"),
      h("div", { class: "row" }, text, h("button", { type: "button", onclick: async () => {
        try {
          await navigator.clipboard.writeText(made.secret);
          copied.textContent = " copied";
        } catch {
          getSelection().selectAllChildren(text);
          copied.textContent = " the clipboard is not available here: selected, press Ctrl+C";
        }
      } }, "Copy"), copied));
    name.value = "";
    refresh();
  }, { class: "primary", "data-testid": "create-token" });
  return {
    element: h("section", { class: "card" }, h("h2", {}, "API tokens"), where, list,
      h("h3", {}, "New token"), h("div", { class: "row" }, field("For user", user), field("Name", name)),
      create, formSlot, secret),
    setUsers(users) {
      names = new Map(users.map((u) => [u.id, u.name]));
      const chosen = user.value;
      fill(user, users.map((u) => h("option", { value: String(u.id), selected: String(u.id) === chosen }, `${u.name} (${u.role})`)));
      refresh();
    },
  };
}

function auditSection() {
  const verdict = h("div", { "data-testid": "audit-verify" });
  const list = h("div", { "data-testid": "audit" });
  const where = slot();
  const kind = h("input", { placeholder: "kind starts with…", "aria-label": "Filter by kind" });
  const pages = []; // the before_id of each page shown so far
  const pageText = h("span");

  async function verify() {
    const v = await run(verdict, "Verify the audit chain", () => api.get("/audit/verify"));
    if (!v) return;
    fill(verdict, v.ok
      ? badge(`chain verified: ${v.rows} entries, head ${v.head_hash ? v.head_hash.slice(0, 16) : "—"}…`, "ok")
      : badge(`chain BROKEN at entry ${v.first_bad_id}: ${v.reason}`, "bad"));
  }
  const fetchPage = newest((beforeId) => run(where, "Audit log", () => api.get("/audit",
    { kind_prefix: kind.value.trim(), before_id: beforeId, limit: AUDIT_PAGE })));
  async function page(beforeId) {
    const rows = await fetchPage(beforeId);
    if (!rows) return;
    pageText.textContent = `page ${pages.length + 1}`;
    fill(list, rows.length === 0 ? h("p", {}, "No entries.") : table(["Id", "Time", "User", "Session", "Kind", "Payload"], rows.map((e) => [
      String(e.id), when(e.t_utc), e.user_id === null ? "—" : String(e.user_id),
      e.treatment_id === null ? "—" : String(e.treatment_id), e.kind,
      h("code", { class: "payload" }, JSON.stringify(e.payload))]), { class: "compact" }));
    older.disabled = rows.length < AUDIT_PAGE;
    older.onclick = () => { pages.push(rows[rows.length - 1].id); page(pages[pages.length - 1]); };
    newer.disabled = pages.length === 0;
  }
  const older = h("button", { type: "button" }, "Older →");
  const newer = h("button", { type: "button", onclick: () => { pages.pop(); page(pages[pages.length - 1]); } }, "← Newer");
  kind.addEventListener("change", () => { pages.length = 0; page(undefined); });
  verify();
  page(undefined);
  return h("section", { class: "card" }, h("h2", {}, "Audit log"), verdict,
    h("div", { class: "row" }, field("Kind", kind), newer, pageText, older,
      h("button", { type: "button", onclick: verify }, "Verify again")),
    where, list);
}

export function mountAdmin(view, ctx) {
  if (ctx.me.role !== "admin") {
    fill(view, errorView({ message: "administrators only" }, "Open the admin page"));
    return;
  }
  const tokens = tokensSection();
  fill(view, h("h1", {}, "Administration"),
    h("div", { class: "columns even" }, usersSection(ctx.me, (users) => tokens.setUsers(users)), tokens.element),
    auditSection());
}
