// Plots on uPlot (vendor/uplot, MIT): a live plot over a scrolling window, a min/max band plot
// of a whole session, and a line plot of rows. Every axis says its unit. Time is t_s, the
// robot's period clock [s]; events and the replay's cursor are drawn as vertical lines.

import uPlot from "../vendor/uplot/uPlot.esm.js";
import { h } from "./dom.js";

const COLORS = ["#1f6feb", "#d9480f", "#2f9e44", "#9c36b5", "#e8590c", "#0b7285"];
const HEIGHT = 170;

function sized(container) {
  return Math.max(240, Math.floor(container.clientWidth || 600));
}

/** Keep `plot` as wide as its container (returns the disconnect function). */
function followWidth(plot, container, height) {
  const observer = new ResizeObserver(() => plot.setSize({ width: sized(container), height }));
  observer.observe(container);
  return () => observer.disconnect();
}

/** A uPlot plugin drawing vertical lines: `marks()` gives [{t, label, kind}]. */
function marksPlugin(marks) {
  return {
    hooks: {
      draw: [(u) => {
        const { ctx } = u;
        const { top, height, left, width } = u.bbox;
        ctx.save();
        ctx.font = `${Math.round(10 * devicePixelRatio)}px system-ui, sans-serif`;
        marks().forEach((mark, i) => {
          const x = Math.round(u.valToPos(mark.t, "x", true));
          if (x < left || x > left + width) return;
          ctx.strokeStyle = mark.color || "rgba(120,120,120,0.8)";
          ctx.lineWidth = (mark.width || 1) * devicePixelRatio;
          ctx.setLineDash(mark.dash || []);
          ctx.beginPath();
          ctx.moveTo(x, top);
          ctx.lineTo(x, top + height);
          ctx.stroke();
          if (mark.label) { // three rows of labels, so that close events stay readable
            ctx.fillStyle = mark.color || "#555";
            ctx.fillText(mark.label, x + 3, top + (12 + 11 * (i % 3)) * devicePixelRatio);
          }
        });
        ctx.restore();
      }],
    },
  };
}

function axes(unit, xFormat) {
  return [
    { label: "t [s]", values: xFormat, size: 36 },
    { label: unit, size: 56 },
  ];
}

/**
 * A live plot: `series` [{key, label, convert}] read from each telemetry message; the x range
 * is the last `windowS` seconds of t_s. `readout` shows each series' newest value with its
 * unit (elements marked data-live=<key>).
 */
export class LivePlot {
  constructor(container, { title, unit, series, windowS = 20, digits = 1 }) {
    this.series = series;
    this.unit = unit;
    this.windowS = windowS;
    this.digits = digits;
    this.x = [];
    this.y = series.map(() => []);
    this.readout = h("div", { class: "readout" });
    this.values = series.map((s, i) =>
      h("span", { class: "value", "data-live": s.key, style: `color: ${COLORS[i]}` }, `${s.label} — ${unit}`));
    this.readout.append(...this.values);
    const holder = h("div", { class: "plot-canvas" });
    container.append(h("div", { class: "plot" }, h("h4", {}, title), this.readout, holder));
    const latest = () => (this.x.length ? this.x[this.x.length - 1] : 0);
    this.plot = new uPlot({
      width: sized(container),
      height: HEIGHT,
      legend: { show: false },
      cursor: { show: false },
      scales: {
        x: { time: false, range: () => [latest() - windowS, latest()] },
      },
      axes: axes(unit, (u, splits) => splits.map((v) => String(Math.round(v - latest()) || 0))),
      series: [{}, ...series.map((s, i) => ({ label: s.label, stroke: COLORS[i], width: 1.5, spanGaps: false }))],
    }, [this.x, ...this.y], holder);
    this.unfollow = followWidth(this.plot, container, HEIGHT);
    this.pending = false;
  }

  /** Add one telemetry message (values converted to the plot's unit; null is a gap). */
  push(message) {
    const t = message.t_s;
    if (this.x.length && t <= this.x[this.x.length - 1]) {
      if (t < this.x[this.x.length - 1] - 1) this.clear(); // the worker restarted: a new clock
      else return;
    }
    this.x.push(t);
    this.series.forEach((s, i) => this.y[i].push(s.convert(message)));
    const oldest = t - this.windowS - 1;
    let drop = 0;
    while (drop < this.x.length && this.x[drop] < oldest) drop += 1;
    if (drop) {
      this.x.splice(0, drop);
      this.y.forEach((values) => values.splice(0, drop));
    }
    this.series.forEach((s, i) => {
      const value = this.y[i][this.y[i].length - 1];
      this.values[i].textContent = `${s.label} ${value === null ? "—" : value.toFixed(this.digits)} ${this.unit}`;
    });
    if (!this.pending) {
      this.pending = true;
      requestAnimationFrame(() => {
        this.pending = false;
        this.plot.setData([this.x, ...this.y]);
      });
    }
  }

  clear() {
    this.x.length = 0;
    this.y.forEach((values) => { values.length = 0; });
  }

  destroy() {
    this.unfollow();
    this.plot.destroy();
  }
}

/**
 * A plot of spans [t0, t1] with per-span min/max bands, or plain lines of rows.
 * `series`: [{label, lower: [...], upper: [...]}] (bands) or [{label, values: [...]}] (lines).
 * `marks()`: the vertical lines (events, the replay's cursor); `onSelect(t0, t1)`: a dragged
 * range.
 */
export function timePlot(container, { title, unit, x, series, marks = () => [], onSelect, syncKey }) {
  const columns = [x];
  const options = [{}];
  const bands = [];
  series.forEach((s, i) => {
    const color = COLORS[i % COLORS.length];
    if (s.values) {
      columns.push(s.values);
      options.push({ label: s.label, stroke: color, width: 1.25 });
    } else {
      columns.push(s.upper, s.lower);
      options.push({ label: `${s.label} max`, stroke: color, width: 1 },
        { label: `${s.label} min`, stroke: color, width: 1 });
      bands.push({ series: [columns.length - 2, columns.length - 1], fill: `${color}40` });
    }
  });
  const holder = h("div", { class: "plot-canvas" });
  const key = series.map((s, i) => h("span", { class: "value", style: `color: ${COLORS[i % COLORS.length]}` }, s.label));
  container.append(h("div", { class: "plot" }, h("h4", {}, title), h("div", { class: "readout" }, key), holder));
  const hooks = {};
  if (onSelect) {
    hooks.setSelect = [(u) => {
      if (u.select.width < 4) return;
      onSelect(u.posToVal(u.select.left, "x"), u.posToVal(u.select.left + u.select.width, "x"));
    }];
  }
  const plot = new uPlot({
    width: sized(container),
    height: HEIGHT,
    scales: { x: { time: false } },
    axes: axes(unit),
    series: options,
    bands,
    cursor: { drag: { x: true, y: false, setScale: false }, sync: syncKey ? { key: syncKey } : undefined },
    legend: { show: false },
    hooks,
    plugins: [marksPlugin(marks)],
  }, columns, holder);
  const unfollow = followWidth(plot, container, HEIGHT);
  return { plot, redraw: () => plot.redraw(false), destroy: () => { unfollow(); plot.destroy(); } };
}
