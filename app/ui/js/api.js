// Talking to the Concord API from the page: the key (sessionStorage), problem+json errors,
// and the binary frame payload (layout: app/viewer_payload.py).

const KEY = "concord.apiKey";
const PREFIX = "/api/v1";
let keyHeader = "X-API-Key";

export class ApiError extends Error {
  constructor(status, problem) {
    super(problem.detail || problem.title || `HTTP ${status}`);
    this.status = status;
    this.problem = problem;
  }
}

export async function loadConfig() {
  const r = await fetch("/ui/config.json");
  if (r.ok) keyHeader = (await r.json()).api_key_header || keyHeader;
}

export const getKey = () => sessionStorage.getItem(KEY);
export const setKey = (k) => sessionStorage.setItem(KEY, k);
export const clearKey = () => sessionStorage.removeItem(KEY);

// Called with the ApiError of every 401, so the app can send the reviewer back to sign in.
let onUnauthorized = () => {};
export const setUnauthorizedHandler = (fn) => { onUnauthorized = fn; };

/** fetch under /api/v1 with the key; JSON (or an ArrayBuffer for binary bodies) back.
 *  Non-2xx answers throw ApiError carrying the RFC 9457 problem. */
export async function api(path, { method = "GET", body, keepalive = false, key } = {}) {
  const headers = { [keyHeader]: key ?? getKey() ?? "" };
  let payload = body;
  if (body !== undefined && !(body instanceof FormData)) {
    headers["Content-Type"] = "application/json";
    payload = JSON.stringify(body);
  }
  let r;
  try {
    r = await fetch(PREFIX + path, { method, headers, body: payload, keepalive });
  } catch (exc) {
    throw new ApiError(0, { detail: "cannot reach the Concord server (network error)" });
  }
  if (!r.ok) {
    let problem;
    try { problem = await r.json(); } catch { problem = { detail: r.statusText }; }
    const err = new ApiError(r.status, problem);
    if (r.status === 401) onUnauthorized(err);
    throw err;
  }
  const type = r.headers.get("content-type") || "";
  return type.includes("json") ? r.json() : r.arrayBuffer();
}

const TYPED = {
  float32: Float32Array, uint32: Uint32Array, uint8: Uint8Array, int8: Int8Array,
  uint16: Uint16Array, int32: Int32Array,
};

/** Parse a viewer payload: {header, arrays: name -> typed array view (no copy)}. */
export function parseFrame(buf) {
  const magic = new TextDecoder().decode(new Uint8Array(buf, 0, 4));
  if (magic !== "CVF1") throw new Error("not a frame payload");
  const n = new DataView(buf).getUint32(4, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 8, n)));
  const base = 8 + n;
  const arrays = {};
  for (const [name, spec] of Object.entries(header.arrays)) {
    const T = TYPED[spec.dtype];
    const count = spec.shape.reduce((a, b) => a * b, 1);
    arrays[name] = new T(buf, base + spec.offset, count);
  }
  return { header, arrays };
}
