// Lease panel: who operates the rig, claim and release, the heartbeat that keeps the lease.
//
// GET /api/lease answers {held, holder, expires_in_s, ttl_s}; POST /api/lease {name} answers
// {token, holder, ttl_s, expires_in_s}. Whether *we* hold it is known from our own token: a
// heartbeat that succeeds proves it, a 401/403 disproves it.

import { ApiError } from "./api.js";
import { $, el, toast } from "./dom.js";

const REFRESH_MS = 3000; // who holds the lease, for every tab
// The heartbeat comes three times per lease lifetime (ttl_s from the server), so one late
// timer on a busy computer does not lose the lease.
const beatMs = (ttlS) => Math.max(1000, (1000 * ttlS) / 3);

export class LeasePanel {
  constructor(ctx) {
    this.ctx = ctx;
    this.heartbeatTimer = null;
    this.ttlS = 10;
    this.initialised = false;
    setInterval(() => this.refresh(), REFRESH_MS);
    $("#lease-name").value = ctx.api.name;
    $("#lease-claim").addEventListener("click", () => this.claim());
    $("#lease-name").addEventListener("keydown", (e) => e.key === "Enter" && this.claim());
    $("#lease-release").addEventListener("click", () => this.release());
    ctx.bus.on("lease-lost", ({ holder }) => {
      ctx.api.setLease(null);
      this.show(holder ?? null, false);
      this.refresh();
    });
    ctx.bus.on("lease-check", () => this.refresh());
    ctx.bus.on("state", (s) => {
      const holder = s.lease ? s.lease.holder : null; // StateOut.lease: null or {holder, ...}
      if (holder !== ctx.state.lease.holder) this.refresh();
    });
  }

  async refresh() {
    const { api, state } = this.ctx;
    let info;
    try {
      info = await api.get("/api/lease", { auth: false });
    } catch {
      return;
    }
    this.ttlS = info.ttl_s;
    const holder = info.held ? info.holder : null;
    if (api.token && holder === null) api.setLease(null);
    const mine = Boolean(api.token) && holder !== null && (state.lease.mine || holder === api.name);
    this.show(holder, mine);
  }

  show(holder, mine) {
    const { state, bus } = this.ctx;
    const changed = state.lease.holder !== holder || state.lease.mine !== mine;
    if (!changed && this.initialised) return;
    this.initialised = true;
    state.lease = { holder, mine };
    document.body.classList.toggle("operator", mine);
    document.body.classList.toggle("viewer", !mine);
    document.body.dataset.lease = mine ? "mine" : holder ? "other" : "free";
    const who = el("b", {}, holder || "");
    const status = $("#lease-status");
    if (mine) status.replaceChildren("You operate the rig as ", who);
    else if (holder) status.replaceChildren("Operated by ", who, " — you are watching");
    else status.replaceChildren("Nobody operates the rig — claim control to operate");
    $("#lease-claim").hidden = mine;
    $("#lease-name").hidden = mine;
    $("#lease-release").hidden = !mine;
    $("#readonly-note").hidden = mine;
    if (mine && !this.heartbeatTimer) this.heartbeatTimer = setInterval(() => this.heartbeat(), beatMs(this.ttlS));
    if (!mine && this.heartbeatTimer) {
      clearInterval(this.heartbeatTimer);
      this.heartbeatTimer = null;
    }
    bus.emit("lease", { holder, mine });
  }

  async claim() {
    const { api, explain, bus } = this.ctx;
    const name = $("#lease-name").value.trim();
    if (!name) {
      toast("Type your name first, so others see who operates the rig");
      $("#lease-name").focus();
      return;
    }
    try {
      const res = await api.post("/api/lease", { name }, { auth: Boolean(api.token) });
      api.setLease(res.token, name);
      this.ttlS = res.ttl_s;
      this.show(res.holder, true);
      toast(`You now operate the rig, ${name}`, "ok");
      bus.emit("lease-claimed");
    } catch (err) {
      if (err instanceof ApiError && err.holder) toast(`The rig is operated by ${err.holder}`);
      else toast(explain(err));
      this.refresh();
    }
  }

  async release() {
    const { api, explain } = this.ctx;
    try {
      await api.delete("/api/lease");
    } catch (err) {
      if (!(err instanceof ApiError) || ![401, 403, 404].includes(err.status)) {
        toast(explain(err));
        return;
      }
    }
    api.setLease(null);
    this.show(null, false);
    this.refresh();
  }

  async heartbeat() {
    const { api } = this.ctx;
    if (!api.token) return;
    try {
      const info = await api.post("/api/lease/heartbeat");
      this.show(info.holder, true);
    } catch (err) {
      if (err instanceof ApiError && [401, 403, 409].includes(err.status)) {
        api.setLease(null);
        this.show(err.holder ?? null, false);
        toast("Your lease expired or was revoked; claim it again to operate");
      }
    }
  }
}
