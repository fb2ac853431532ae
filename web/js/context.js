// What the panels share: the REST client, one state object, and an event bus between panels
// (a panel never calls another; it announces what changed and the others listen).
//
// Events: "lease" {holder, mine} · "mode" {mode, reason} · "state" (GET /api/state body) ·
// "controller" {name, gains} · "runs-changed" · "lease-lost" {holder} · "lease-check".

import { Api, ApiError } from "./api.js";

export class Bus extends EventTarget {
  emit(type, detail = {}) {
    this.dispatchEvent(new CustomEvent(type, { detail }));
  }

  on(type, fn) {
    this.addEventListener(type, (e) => fn(e.detail));
  }
}

export function createContext() {
  const api = new Api();
  const bus = new Bus();
  const state = {
    mode: "IDLE",
    reason: "",
    lease: { holder: null, mine: false },
    controller: null, // {name, gains} as GET /api/controller answers
    reference: null,
    torqueLimit: null, // [N m] from GET /api/model
    schema: null, // see schema.js
    capabilities: { home: false, resetRig: false }, // from /openapi.json
  };
  /** A readable message for an error; a lost lease is announced on the bus. */
  function explain(err) {
    if (err instanceof ApiError) {
      if (err.status === 401 || err.status === 403) bus.emit("lease-lost", { holder: err.holder });
      else if (err.status === 409 && err.holder) bus.emit("lease-check");
      return err.message;
    }
    return String(err && err.message ? err.message : err);
  }
  return { api, bus, state, explain };
}
