// The 3D view panel: viser's client in an iframe (switched off on a weak computer, the choice
// remembered), its frame rate paced so the charts keep theirs (see pacer.js).
//
// The iframe's websocket is tagged with this page's view tag (/viser?view=<tag>, passed to
// viser's client as its ?websocket= server URL), so the server knows which viser client is
// this page's and can show a replay in this viewer's 3D view only (see replay.js).

import { $ } from "./dom.js";

const KEY = "flexlab.view3d";

export class View3dPanel {
  constructor(ctx, { pacer, pageFps }) {
    this.ctx = ctx;
    this.pacer = pacer;
    const ws = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/viser`;
    this.src = ctx.state.viewTag ? `/viser/?websocket=${encodeURIComponent(`${ws}?view=${ctx.state.viewTag}`)}` : "/viser/";
    $("#view-toggle").addEventListener("click", () => this.set(!ctx.state.view3d));
    // Pace the 3D view from its first frame on (its client reads requestAnimationFrame per call).
    $("#viser").addEventListener("load", (e) => {
      if (e.target.getAttribute("src") !== "about:blank") pacer.attach(e.target.contentWindow);
    });
    setInterval(() => {
      if (ctx.state.view3d && pacer.win && !document.hidden) pacer.adapt(pageFps());
    }, 1000);
  }

  /** On unless this browser switched it off before. */
  restore() {
    this.set(localStorage.getItem(KEY) !== "off");
  }

  set(on) {
    this.ctx.state.view3d = on;
    localStorage.setItem(KEY, on ? "on" : "off");
    const frame = $("#viser");
    if (on && frame.getAttribute("src") !== this.src) frame.setAttribute("src", this.src);
    if (!on) frame.setAttribute("src", "about:blank");
    frame.hidden = !on;
    $("#live").classList.toggle("no-3d", !on);
    $("#view-toggle").textContent = on ? "Hide 3D" : "Show 3D";
  }
}
