// REST client for the lab server: JSON in and out, the operator lease's bearer token, and
// errors turned into readable messages (the server's error body names the field or the holder).

const TOKEN_KEY = "flexlab.lease.token";
const NAME_KEY = "flexlab.lease.name";

export class ApiError extends Error {
  constructor(status, body, fallback) {
    super(ApiError.describe(status, body, fallback));
    this.status = status;
    this.body = body;
    this.field = body && typeof body === "object" ? body.field ?? null : null;
    this.holder = body && typeof body === "object" ? body.holder ?? null : null;
  }

  static describe(status, body, fallback) {
    if (body && typeof body === "object") {
      if (typeof body.message === "string") return body.message;
      const d = body.detail;
      if (typeof d === "string") return d;
      if (Array.isArray(d) && d.length) {
        const e = d[0];
        const loc = Array.isArray(e.loc) ? e.loc.filter((p) => p !== "body").join(".") : "";
        return loc ? `${loc}: ${e.msg}` : String(e.msg);
      }
      if (d && typeof d === "object" && typeof d.message === "string") return d.message;
    }
    return fallback || `HTTP ${status}`;
  }
}

/** This tab's own random id (kept in its sessionStorage for as long as the tab lives). */
function tabId() {
  let id = sessionStorage.getItem("flexlab-tab");
  if (!id) {
    id = Array.from(crypto.getRandomValues(new Uint8Array(16)), (b) => b.toString(16).padStart(2, "0")).join("");
    sessionStorage.setItem("flexlab-tab", id);
  }
  return id;
}

export class Api {
  constructor(base = "") {
    this.base = base;
    // Per tab: a second tab of the same browser is another viewer until it claims the lease.
    this.token = sessionStorage.getItem(TOKEN_KEY);
    this.name = sessionStorage.getItem(NAME_KEY) || "";
  }

  setLease(token, name) {
    this.token = token;
    this.name = name || this.name;
    if (token) {
      sessionStorage.setItem(TOKEN_KEY, token);
      sessionStorage.setItem(NAME_KEY, this.name);
    } else {
      sessionStorage.removeItem(TOKEN_KEY);
    }
  }

  async call(method, path, body, { auth = true, timeoutMs = 8000 } = {}) {
    const headers = { Accept: "application/json" };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    if (auth && this.token) headers.Authorization = `Bearer ${this.token}`;
    headers["X-Flexlab-Tab"] = tabId(); // a revoke's rejoin block follows this tab, not the name
    const ctl = new AbortController();
    const timer = setTimeout(() => ctl.abort(), timeoutMs);
    let res;
    try {
      res = await fetch(this.base + path, {
        method,
        headers,
        body: body === undefined ? undefined : JSON.stringify(body),
        signal: ctl.signal,
      });
    } catch (err) {
      throw new ApiError(0, null, `${method} ${path}: ${err.name === "AbortError" ? "timed out" : "server unreachable"}`);
    } finally {
      clearTimeout(timer);
    }
    const text = await res.text();
    let data = null;
    if (text) {
      try {
        data = JSON.parse(text);
      } catch {
        data = text;
      }
    }
    if (!res.ok) throw new ApiError(res.status, data, `${method} ${path}: HTTP ${res.status}`);
    return data;
  }

  get(path, opts) {
    return this.call("GET", path, undefined, opts);
  }
  put(path, body, opts) {
    return this.call("PUT", path, body, opts);
  }
  patch(path, body, opts) {
    return this.call("PATCH", path, body, opts);
  }
  post(path, body, opts) {
    return this.call("POST", path, body, opts);
  }
  delete(path, opts) {
    return this.call("DELETE", path, undefined, opts);
  }
}
