// The control lock, its heartbeat, and STOP: who may move the robot, and stopping it from
// anywhere (the safety bar's buttons, Space or Escape).

import * as api from "./api.js";
import { clock } from "./format.js";

/** While holding the lock the console beats this often [ms]; motion needs a beat < 1 s old. */
const HEARTBEAT_MS = 300;
/** GET /api/v1/control this often [ms] (lock holder, session on the robot, allowed commands). */
const POLL_MS = 1000;

const TEXT_ENTRY = new Set(["text", "password", "search", "email", "number", "url", "tel"]);

/** True when a keypress on `target` types text (Space there is a space, not a stop). */
function typesText(target) {
  if (!(target instanceof HTMLElement)) return false;
  if (target.isContentEditable || target.tagName === "TEXTAREA") return true;
  return target.tagName === "INPUT" && TEXT_ENTRY.has(target.type);
}

export class Control {
  /** @param me the logged-in user {id, name, role}. */
  constructor(me) {
    this.me = me;
    this.canMove = me.role === "admin" || me.role === "operator";
    this.status = null; // GET /api/v1/control
    this.error = null; // the latest failure of the poll or the heartbeat, in words
    this.lockNote = null; // why the heartbeat stopped, when it did
    this.stopReply = null; // {at, text, ok}
    this.listeners = new Set();
    this.beat = null;
    this.poller = null;
    this.stopping = false;
    this.onKey = (event) => this.key(event);
    this.onKeyUp = (event) => this.keyUp(event);
  }

  on(handler) {
    this.listeners.add(handler);
    return () => this.listeners.delete(handler);
  }

  changed() {
    for (const handler of this.listeners) handler(this);
  }

  start() {
    this.poll();
    this.poller = setInterval(() => this.poll(), POLL_MS);
    if (this.canMove) {
      window.addEventListener("keydown", this.onKey, { capture: true });
      window.addEventListener("keyup", this.onKeyUp, { capture: true });
    }
  }

  stopAll() {
    clearInterval(this.poller);
    this.stopBeating();
    window.removeEventListener("keydown", this.onKey, { capture: true });
    window.removeEventListener("keyup", this.onKeyUp, { capture: true });
  }

  /** The id of the session on the robot, or null. */
  get activeSession() {
    return this.status ? this.status.active_session_id : null;
  }

  /** The worker's session summary (state, cause, allowed commands), or null. */
  get workerSession() {
    return this.status ? this.status.worker_session : null;
  }

  /** True when this user holds the control lock. */
  get holding() {
    const lock = this.status && this.status.lock;
    return Boolean(lock && lock.held && lock.holder && lock.holder.user_id === this.me.id);
  }

  async poll() {
    try {
      this.status = await api.get("/control");
      this.error = null;
    } catch (error) {
      this.error = `control status: ${error.detail}`;
    }
    if (this.holding) this.startBeating();
    this.changed();
  }

  startBeating() {
    if (this.beat !== null) return;
    this.lockNote = null;
    this.beat = setInterval(() => this.heartbeat(), HEARTBEAT_MS);
  }

  stopBeating() {
    clearInterval(this.beat);
    this.beat = null;
  }

  async heartbeat() {
    try {
      const lock = await api.post("/control/heartbeat");
      if (this.status) this.status.lock = lock;
    } catch (error) {
      if (error.status === 409 || error.status === 403) {
        this.stopBeating();
        this.lockNote = `You no longer hold the control lock (${error.detail}). Take it again to start motion.`;
        await this.poll();
      } else {
        this.error = `heartbeat: ${error.detail}`;
        this.changed();
      }
    }
  }

  /** Take the lock (`takeOver`: an admin takes it from its holder). */
  async take(takeOver = false) {
    const lock = await api.post("/control/lock", takeOver ? { take_over: true } : undefined);
    this.status = { ...(this.status || {}), lock };
    this.startBeating();
    this.changed();
  }

  async release() {
    this.stopBeating();
    const lock = await api.del("/control/lock");
    this.status = { ...(this.status || {}), lock };
    this.changed();
  }

  /** STOP: POST /api/v1/control/stop (no lock needed); the reply is shown in the bar. */
  async stop(how) {
    if (this.stopping) return;
    this.stopping = true;
    const at = new Date();
    try {
      const session = await api.post("/control/stop");
      const cause = session.cause ? ` (${session.cause})` : "";
      this.stopReply = { ok: true, text: `STOP (${how}) sent at ${clock(at)}: session ${session.state}${cause}` };
    } catch (error) {
      this.stopReply = { ok: false, text: `STOP (${how}) at ${clock(at)} FAILED (${error.status ? `HTTP ${error.status}` : "no answer"}): ${error.detail}` };
    } finally {
      this.stopping = false;
    }
    await this.poll();
  }

  /** RETRACT the session on the robot: the coil backs off along its axis. */
  async retract() {
    const id = this.activeSession;
    const at = new Date();
    if (id === null) {
      this.stopReply = { ok: false, text: `RETRACT at ${clock(at)}: no session is on the robot (use STOP)` };
    } else {
      try {
        const session = await api.post(`/sessions/${id}/retract`);
        this.stopReply = { ok: true, text: `RETRACT sent at ${clock(at)}: session ${session.state}` };
      } catch (error) {
        this.stopReply = { ok: false, text: `RETRACT at ${clock(at)} refused (${error.status ? `HTTP ${error.status}` : "no answer"}): ${error.detail}` };
      }
    }
    await this.poll();
  }

  key(event) {
    if (event.key === "Escape") {
      event.preventDefault();
      this.stop("Escape");
    } else if (event.code === "Space" && !typesText(event.target)) {
      event.preventDefault(); // not a page scroll, not a button press
      event.stopPropagation();
      if (!event.repeat) this.stop("Space");
    }
  }

  keyUp(event) {
    if (event.code === "Space" && !typesText(event.target)) {
      event.preventDefault(); // a focused button must not fire on Space's release either
      event.stopPropagation();
    }
  }
}
