// The 3D view (viser, through the server) in a sandboxed iframe, kept apart from STOP.
//
// Isolation. The iframe loads a view-key URL (POST /api/v1/view/keys -> /view/k/<key>/) with
// sandbox="allow-scripts"; the server sends the same sandbox as a CSP header. A sandboxed
// document has an opaque origin, and Chromium renders it in a renderer process of its own,
// so a frame of the view that takes seconds to render (WebGL without a GPU) blocks that
// process, not this page: the STOP button, Space and Escape keep working.
//
// Keys. A key pressed while the iframe has the keyboard focus goes to the view's process,
// where this page cannot see it. So the view never keeps the focus: as soon as it takes it
// (a click to turn the scene), the focus comes back to this page; dragging still turns the
// scene (pointer events do not need the focus).
//
// Software WebGL. Where WebGL runs on the CPU (SwiftShader, llvmpipe: no GPU), the view
// renders on the CPU all the time; on a small machine that also runs the console server it
// takes the CPU the server needs (a console on 2 cores lost its worker heartbeat so). There
// the view starts off, saying why, and the operator can show it (remembered for this tab).
//
// Fallback. A browser that renders the view in this page's process anyway (no isolation of
// sandboxed frames) would be blocked by it: the watchdog pauses the view (the iframe
// removed, the reason shown) when a task of the view longer than STALL_MS blocks this page;
// the operator can show it again. The choice holds for this tab (sessionStorage).

import * as api from "./api.js";
import { fill, h } from "./dom.js";

/** A task of the view this long [ms] seen on this page's main thread pauses it. */
const STALL_MS = 1000;
const KEY = "coilpilot.view3d.paused";
const SOFTWARE_OK_KEY = "coilpilot.view3d.softwareOk";

/** The WebGL renderer's name when it renders on the CPU, else null. */
function softwareRenderer() {
  try {
    const gl = document.createElement("canvas").getContext("webgl");
    if (!gl) return null;
    const info = gl.getExtension("WEBGL_debug_renderer_info");
    const renderer = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
    const lose = gl.getExtension("WEBGL_lose_context");
    if (lose) lose.loseContext();
    return /swiftshader|llvmpipe|softpipe|software/i.test(renderer) ? renderer : null;
  } catch {
    return null;
  }
}

export function view3d() {
  const element = h("div", { class: "view3d-box" });
  let observer = null;
  let frame = null;
  let gone = false;

  function keepFocus() {
    // blur fires on this window as the focus moves into the iframe; taking it back works
    // once that move is over, hence the timeout
    setTimeout(() => {
      if (frame && document.activeElement === frame) frame.blur();
    }, 0);
  }

  async function show() {
    sessionStorage.removeItem(KEY);
    sessionStorage.setItem(SOFTWARE_OK_KEY, "1");
    fill(element, h("div", { class: "view3d paused" }, "Opening the 3D view…"));
    let key;
    try {
      key = await api.post("/view/keys");
    } catch (error) {
      fill(element, h("div", { class: "view3d paused", "data-testid": "view3d-paused" },
        h("p", { class: "error" }, `The 3D view could not open (HTTP ${error.status}): ${error.detail}`),
        h("button", { type: "button", onclick: show }, "Try again")));
      return;
    }
    if (gone) return;
    frame = h("iframe", { class: "view3d", title: "3D view: robot, coil, head, target, plan",
      sandbox: "allow-scripts", referrerpolicy: "no-referrer", src: key.url, "data-testid": "view3d" });
    fill(element, frame,
      h("p", { class: "hint view3d-note" }, "Drag to turn the scene. The view runs apart from this page: "
        + "STOP, Space and Escape work even while it renders. ",
      h("a", { href: key.url, target: "_blank", rel: "noopener noreferrer" }, "Open it in its own window")));
    watch();
  }

  function pause(reason) {
    sessionStorage.setItem(KEY, reason);
    if (observer) observer.disconnect();
    observer = null;
    frame = null;
    fill(element, h("div", { class: "view3d paused", "data-testid": "view3d-paused" },
      h("p", {}, `3D view paused: ${reason}`),
      h("button", { type: "button", onclick: show }, "Show the 3D view again")));
  }

  function watch() {
    if (!("PerformanceObserver" in window)
      || !PerformanceObserver.supportedEntryTypes.includes("longtask")) return;
    observer = new PerformanceObserver((list) => {
      // "self": this page's own code; anything else (the iframe, or unknown) counts
      const theirs = list.getEntries().filter((entry) => entry.name !== "self");
      const longest = Math.max(0, ...theirs.map((entry) => entry.duration));
      if (longest > STALL_MS) {
        pause(`this browser runs it in the console's own process, and it blocked this page for `
          + `${(longest / 1000).toFixed(1)} s (3D rendering without a GPU?), which would delay STOP. `
          + "Space, Escape and the STOP button work without it.");
      }
    });
    observer.observe({ type: "longtask" });
  }

  function offForSoftware(renderer) {
    const found = /swiftshader|llvmpipe|softpipe/i.exec(renderer);
    const name = found ? found[0] : renderer.slice(0, 60);
    fill(element, h("div", { class: "view3d paused", "data-testid": "view3d-off" },
      h("p", {}, `3D view off: this browser renders 3D on the CPU (${name}, no GPU), and the view would `
        + "keep a CPU core busy; on a machine that also runs the console that can delay the server."),
      h("button", { type: "button", "data-testid": "view3d-show", onclick: show }, "Show the 3D view")));
  }

  window.addEventListener("blur", keepFocus);
  const paused = sessionStorage.getItem(KEY);
  const software = sessionStorage.getItem(SOFTWARE_OK_KEY) ? null : softwareRenderer();
  if (paused) pause(paused);
  else if (software) offForSoftware(software);
  else show();
  return {
    element,
    destroy: () => {
      gone = true;
      window.removeEventListener("blur", keepFocus);
      if (observer) observer.disconnect();
    },
  };
}
