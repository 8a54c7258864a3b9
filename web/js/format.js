// Numbers for people: the API speaks SI (m, N, rad, s); the console shows mm, N, deg, s, and
// always the unit. A value that does not exist (null, NaN) is shown as "—" with its unit.

const NONE = "—";

function finite(value) {
  return typeof value === "number" && Number.isFinite(value);
}

/** `value` with `digits` decimals and its unit: "12.3 N"; "— N" when missing. */
export function num(value, unit, digits = 1) {
  const text = finite(value) ? value.toFixed(digits) : NONE;
  return unit ? `${text} ${unit}` : text;
}

/** Metres shown as millimetres. */
export function mm(metres, digits = 1) {
  return num(finite(metres) ? metres * 1e3 : null, "mm", digits);
}

/** Radians shown as degrees. */
export function deg(radians, digits = 1) {
  return num(finite(radians) ? (radians * 180) / Math.PI : null, "°", digits);
}

/** Seconds. */
export function sec(seconds, digits = 1) {
  return num(seconds, "s", digits);
}

/** A position (3,) [m] as "(x, y, z) mm". */
export function point(xyz, digits = 1) {
  if (!Array.isArray(xyz) || !xyz.every(finite)) return `${NONE} mm`;
  return `(${xyz.map((v) => (v * 1e3).toFixed(digits)).join(", ")}) mm`;
}

/** hh:mm:ss of a Date (local time). */
export function clock(date) {
  return date.toLocaleTimeString([], { hour12: false });
}

/** An ISO timestamp as local date and time, "2026-03-04 10:21:07". */
export function when(iso) {
  if (!iso) return NONE;
  const d = new Date(iso);
  const pad = (n) => String(n).padStart(2, "0");
  return `${d.getFullYear()}-${pad(d.getMonth() + 1)}-${pad(d.getDate())} ${clock(d)}`;
}

/** An ISO timestamp in a table cell: the time when it is today, else the date. */
export function shortWhen(iso) {
  if (!iso) return NONE;
  const full = when(iso);
  return full.startsWith(when(new Date().toISOString()).slice(0, 10)) ? full.slice(11) : full.slice(0, 10);
}

/** Metres to millimetres (null stays null): for plots. */
export function toMm(metres) {
  return finite(metres) ? metres * 1e3 : null;
}

/** Radians to degrees (null stays null): for plots. */
export function toDeg(radians) {
  return finite(radians) ? (radians * 180) / Math.PI : null;
}
