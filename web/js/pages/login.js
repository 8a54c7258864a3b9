// Login: a user name and password for a bearer token (kept in this tab's sessionStorage).

import * as api from "../api.js";
import { field, fill, h } from "../dom.js";
import { note, run, slot } from "../ui.js";

export function mountLogin(view, { message, loggedIn }) {
  const name = h("input", { name: "name", autocomplete: "username", autofocus: true });
  const password = h("input", { name: "password", type: "password", autocomplete: "current-password" });
  const where = slot();
  const submit = h("button", { type: "submit", class: "primary" }, "Log in");
  const form = h("form", { class: "card login", "data-testid": "login-form" },
    h("h1", {}, "CoilPilot console"),
    message ? note(message, "warn") : null,
    field("User name", name),
    field("Password", password),
    submit, where);
  form.addEventListener("submit", (event) => {
    event.preventDefault();
    run(where, "Log in", async () => {
      const reply = await api.request("POST", "/auth/login",
        { body: { name: name.value, password: password.value }, auth: false });
      api.setToken(reply.token);
      loggedIn({ ...(await api.get("/auth/me")) });
    }, submit);
  });
  fill(view, h("div", { class: "center" }, form));
}
