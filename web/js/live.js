// The live websocket (/ws/live?token=): telemetry at the live rate and worker events
// (server/live.py). It reconnects with backoff after a drop and reports when it went down.

const BACKOFF_S = [0.5, 1, 2, 4, 8];
/** No message for this long on an open socket counts as a drop [s] (telemetry comes at 1-60 Hz). */
const SILENCE_S = 3;

export class LiveStream {
  constructor() {
    this.listeners = { telemetry: new Set(), event: new Set(), status: new Set() };
    this.socket = null;
    this.token = null;
    this.latest = null;
    this.connected = false;
    this.downSince = null;
    this.attempt = 0;
    this.timer = null;
    this.watchdog = null;
    this.lastMessageMs = 0;
  }

  /** Subscribe to "telemetry", "event" or "status"; returns the unsubscribe function. */
  on(kind, handler) {
    this.listeners[kind].add(handler);
    return () => this.listeners[kind].delete(handler);
  }

  emit(kind, value) {
    for (const handler of this.listeners[kind]) {
      try {
        handler(value);
      } catch (error) {
        console.error(error); // one broken view must not stop the others
      }
    }
  }

  /** The connection's state for the banner. */
  status() {
    return {
      connected: this.connected,
      downSince: this.downSince,
      attempt: this.attempt,
      nextInS: this.nextInS ?? null,
    };
  }

  start(token) {
    this.token = token;
    this.connect();
    this.watchdog = setInterval(() => this.checkSilence(), 1000);
  }

  stop() {
    this.token = null;
    clearTimeout(this.timer);
    clearInterval(this.watchdog);
    if (this.socket) this.socket.close(1000, "logged out");
    this.socket = null;
  }

  connect() {
    if (!this.token) return;
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const socket = new WebSocket(
      `${scheme}://${location.host}/ws/live?token=${encodeURIComponent(this.token)}`);
    this.socket = socket;
    socket.onmessage = (message) => this.receive(socket, message);
    socket.onclose = () => this.dropped(socket);
    socket.onerror = () => socket.close();
  }

  receive(socket, message) {
    if (socket !== this.socket) return;
    this.lastMessageMs = performance.now();
    if (!this.connected) {
      this.connected = true;
      this.downSince = null;
      this.attempt = 0;
      this.emit("status", this.status());
    }
    const data = JSON.parse(message.data);
    if (data.kind === "telemetry") {
      this.latest = data;
      this.emit("telemetry", data);
    } else if (data.kind === "event") {
      this.emit("event", data);
    }
  }

  dropped(socket) {
    if (socket !== this.socket || !this.token) return;
    this.socket = null;
    if (this.connected || this.downSince === null) this.downSince = new Date();
    this.connected = false;
    const delay = BACKOFF_S[Math.min(this.attempt, BACKOFF_S.length - 1)];
    this.attempt += 1;
    this.nextInS = delay;
    this.emit("status", this.status());
    clearTimeout(this.timer);
    this.timer = setTimeout(() => this.connect(), delay * 1000);
  }

  checkSilence() {
    const socket = this.socket;
    if (socket && this.connected && performance.now() - this.lastMessageMs > SILENCE_S * 1000) {
      socket.onclose = null;
      socket.close();
      this.dropped(socket);
    }
  }
}
