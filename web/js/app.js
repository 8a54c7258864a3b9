// The console's shell: login state, the live stream and the control lock for the whole tab,
// the disconnected banner, the safety bar, and the hash router (#/home, #/session,
// #/review, #/review/<id>, #/admin, #/login).

import * as api from "./api.js";
import { Control } from "./control.js";
import { fill } from "./dom.js";
import { clock } from "./format.js";
import { LiveStream } from "./live.js";
import { mountSafetyBar } from "./safetybar.js";
import { mountAdmin } from "./pages/admin.js";
import { mountHome } from "./pages/home.js";
import { mountLogin } from "./pages/login.js";
import { mountReviewList } from "./pages/review_list.js";
import { mountReviewSession } from "./pages/review_session.js";
import { mountSession } from "./pages/session.js";
import { Workflow } from "./workflow.js";

const LOGIN_MESSAGE_KEY = "coilpilot.loginMessage";
const PAGES = {
  home: mountHome,
  session: mountSession,
  review: (view, ctx, id) => (id ? mountReviewSession(view, ctx, Number(id)) : mountReviewList(view, ctx)),
  admin: mountAdmin,
};

const view = document.getElementById("view");
const header = document.getElementById("header");
const banner = document.getElementById("banner");
const bar = document.getElementById("safetybar");
let ctx = null; // {me, live, control} while logged in
let unmount = null;

function parseHash() {
  const [page, arg] = location.hash.replace(/^#\/?/, "").split("/");
  return { page: page || "home", arg };
}

function route() {
  if (unmount) unmount();
  unmount = null;
  const { page, arg } = parseHash();
  if (!ctx) {
    if (page !== "login") {
      location.hash = "#/login";
      return;
    }
    const message = sessionStorage.getItem(LOGIN_MESSAGE_KEY);
    sessionStorage.removeItem(LOGIN_MESSAGE_KEY);
    unmount = mountLogin(view, { message, loggedIn });
    return;
  }
  const mount = PAGES[page] || (page === "login" ? null : PAGES.home);
  if (!mount) {
    location.hash = "#/home";
    return;
  }
  for (const link of document.querySelectorAll("#nav a")) {
    link.classList.toggle("current", link.dataset.page === page);
  }
  fill(view);
  unmount = mount(view, ctx, arg) || null;
}

function showBanner(status) {
  if (status.connected || !status.downSince) {
    banner.hidden = true;
    document.body.classList.remove("offline");
    return;
  }
  document.body.classList.add("offline");
  banner.hidden = false;
  const next = status.nextInS === null ? "" : `, next try in ${status.nextInS} s`;
  banner.textContent = `Live connection lost: disconnected since ${clock(status.downSince)}. `
    + `Reconnecting (attempt ${status.attempt}${next}); live values, plots and indicators are frozen.`;
}

function start(me) {
  const live = new LiveStream();
  const control = new Control(me);
  ctx = { me, live, control, workflow: new Workflow(), robotBackend: null };
  header.hidden = false;
  document.getElementById("who").textContent = `${me.name} (${me.role})`;
  document.querySelector('#nav a[data-page="admin"]').hidden = me.role !== "admin";
  live.on("status", showBanner);
  live.start(api.token());
  control.start();
  if (control.canMove) {
    bar.hidden = false;
    mountSafetyBar(bar, control, live);
  }
}

function stop() {
  if (!ctx) return;
  ctx.live.stop();
  ctx.control.stopAll();
  ctx.workflow.reset(); // the next user of this tab starts afresh
  ctx = null;
  header.hidden = true;
  bar.hidden = true;
  banner.hidden = true;
  fill(bar);
}

function loggedIn(me) {
  start(me);
  location.hash = "#/home";
  route();
}

/** Back to the login page, with `message` shown there. */
function logout(message) {
  api.clearToken();
  stop();
  if (message) sessionStorage.setItem(LOGIN_MESSAGE_KEY, message);
  if (location.hash === "#/login") route();
  else location.hash = "#/login";
}

async function boot() {
  api.onUnauthorized((error) => logout(`You were logged out: the console no longer accepts this login `
    + `(it expired, was revoked, or the user was disabled). Log in again. (HTTP 401: ${error.detail})`));
  document.getElementById("logout").addEventListener("click", async () => {
    try {  // revoke the login token on the server; forget it here whatever the answer
      await api.post("/auth/logout");
    } catch (error) {
      // an expired or revoked token is logged out already
    }
    logout("Logged out.");
  });
  window.addEventListener("hashchange", route);
  if (api.token()) {
    try {
      start(await api.get("/auth/me"));
    } catch (error) {
      if (error.status !== 401) {
        api.clearToken();
        sessionStorage.setItem(LOGIN_MESSAGE_KEY, `Could not check your login: ${error.detail}`);
      }
    }
  }
  route();
}

boot();
