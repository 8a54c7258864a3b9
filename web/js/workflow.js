// What the operator has chosen so far in this tab's session workflow (kept in sessionStorage,
// so a reload keeps it). Choosing again drops what was made from the old choice: a new
// subject drops everything after it, a new registration the target and plan, a new
// calibration or target the plan.

const KEY = "coilpilot.workflow";

const EMPTY = {
  subject: null, // GET /subjects/{id}
  calibration: null, // GET /calibrations/{id}
  registration: null, // GET /registrations/{id}
  target: null, // GET /targets/{id}
  session: null, // GET /sessions/{id}
  preview: null, // POST /sessions/{id}/plan
  digitized: {}, // landmark name -> POST /registrations/digitize reply
  scalp: [], // scalp point replies, in order
  run: null, // {run_id} of a calibration run being followed
};

/** Which later choices a new value of each key drops. */
const DROPS = {
  subject: ["registration", "target", "session", "preview", "digitized", "scalp"],
  registration: ["target", "preview"],
  calibration: ["preview"],
  target: ["preview"],
  session: ["preview"],
};

function load() {
  try {
    return { ...EMPTY, ...JSON.parse(sessionStorage.getItem(KEY) || "{}") };
  } catch {
    return { ...EMPTY };
  }
}

export class Workflow {
  constructor() {
    this.state = load();
    this.listeners = new Set();
  }

  on(handler) {
    this.listeners.add(handler);
    return () => this.listeners.delete(handler);
  }

  /** Merge `patch`; a changed id drops what depended on the old one. */
  set(patch) {
    const next = { ...this.state };
    for (const [key, value] of Object.entries(patch)) {
      const before = this.state[key];
      const changed = !before || !value || before.id !== value.id;
      if (changed && DROPS[key]) {
        for (const dropped of DROPS[key]) if (!(dropped in patch)) next[dropped] = EMPTY[dropped];
      }
      next[key] = value;
    }
    this.state = next;
    sessionStorage.setItem(KEY, JSON.stringify(next));
    for (const handler of this.listeners) handler(this.state);
  }

  /** Start a new treatment session for the same subject and setup. */
  newSession() {
    this.set({ session: null, preview: null });
  }

  /** Forget everything (another subject, or logging out). */
  reset() {
    this.set({ ...EMPTY });
  }
}
