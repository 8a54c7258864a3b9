// The 3D view (viser, through the server at /view/) in an iframe, and its watchdog.
//
// A same-origin iframe shares this page's main thread: where the browser renders WebGL in
// software (no GPU), one frame of the view can block the page for seconds, and with it the
// STOP button and the keys. So the view is paused (the iframe removed, the reason shown) when
// a task longer than STALL_MS runs while it is shown; the operator can show it again. The
// choice holds for this tab (sessionStorage).

import * as api from "./api.js";
import { fill, h } from "./dom.js";

/** A main-thread task this long [ms] while the view is shown pauses it. */
const STALL_MS = 1000;
const KEY = "coilpilot.view3d.paused";

export function view3d() {
  const element = h("div", { class: "view3d-box" });
  let observer = null;

  function show() {
    sessionStorage.removeItem(KEY);
    // The token goes in the URL once: the server answers with a cookie and a redirect.
    fill(element, h("iframe", { class: "view3d", title: "3D view: robot, coil, head, target, plan",
      src: `/view/?token=${encodeURIComponent(api.token())}`, "data-testid": "view3d" }));
    watch();
  }

  function pause(reason) {
    sessionStorage.setItem(KEY, reason);
    if (observer) observer.disconnect();
    observer = null;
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
        pause(`it blocked this page for ${(longest / 1000).toFixed(1)} s (3D rendering without a GPU?), `
          + "which would delay STOP. Space, Escape and the STOP button work without it.");
      }
    });
    observer.observe({ type: "longtask" });
  }

  const paused = sessionStorage.getItem(KEY);
  if (paused) pause(paused);
  else show();
  return { element, destroy: () => observer && observer.disconnect() };
}
