// The REST client: every request carries the bearer token from sessionStorage; errors become
// ApiError with the server's own words (`detail`, and for 422 the `problems` field by field).

const BASE = "/api/v1";
const TOKEN_KEY = "coilpilot.token";

/** The login token of this tab (sessionStorage: gone when the tab closes), or null. */
export function token() {
  return sessionStorage.getItem(TOKEN_KEY);
}

export function setToken(value) {
  sessionStorage.setItem(TOKEN_KEY, value);
}

export function clearToken() {
  sessionStorage.removeItem(TOKEN_KEY);
}

/** A refused or failed request: `status` 0 when the server did not answer. */
export class ApiError extends Error {
  constructor(status, detail, problems = [], request = "") {
    super(detail);
    this.status = status;
    this.detail = detail;
    this.problems = problems;
    this.request = request;
  }
}

let unauthorized = () => {};

/** What to do on a 401 (the app returns to the login page with the server's message). */
export function onUnauthorized(handler) {
  unauthorized = handler;
}

function url(path, params) {
  const query = new URLSearchParams();
  for (const [name, value] of Object.entries(params || {})) {
    if (value !== undefined && value !== null && value !== "") query.set(name, String(value));
  }
  const text = query.toString();
  return BASE + path + (text ? `?${text}` : "");
}

async function errorOf(response, request) {
  let detail = `${response.status} ${response.statusText}`;
  let problems = [];
  const text = await response.text();
  try {
    const body = JSON.parse(text);
    if (typeof body.detail === "string") detail = body.detail;
    else if (body.detail !== undefined) detail = JSON.stringify(body.detail);
    if (Array.isArray(body.problems)) problems = body.problems;
  } catch {
    if (text) detail = text.slice(0, 300);
  }
  return new ApiError(response.status, detail, problems, request);
}

/**
 * One request; the parsed JSON body (or the Response itself with `raw: true`).
 * @throws {ApiError} the server refused it, or did not answer (status 0).
 */
export async function request(method, path, { body, params, raw = false, auth = true } = {}) {
  const target = url(path, params);
  const what = `${method} ${BASE}${path}`;
  const headers = {};
  const current = token();
  if (auth && current) headers.Authorization = `Bearer ${current}`;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  let response;
  try {
    response = await fetch(target, {
      method,
      headers,
      body: body === undefined ? undefined : JSON.stringify(body),
      cache: "no-store",
    });
  } catch {
    throw new ApiError(
      0,
      "no answer from the console: the server is down or restarting (the request may not have reached it)",
      [],
      what,
    );
  }
  if (!response.ok) {
    const error = await errorOf(response, what);
    if (response.status === 401 && auth) unauthorized(error);
    throw error;
  }
  if (raw) return response;
  if (response.status === 204) return null;
  return response.json();
}

export const get = (path, params) => request("GET", path, { params });
export const post = (path, body) => request("POST", path, { body });
export const patch = (path, body) => request("PATCH", path, { body });
export const del = (path) => request("DELETE", path);
