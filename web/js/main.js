// FlexLink Lab console: builds the panels and wires them to each other and to the server.
// Each panel is a module of its own (lease, controller, reference, run, runs, model, live,
// 3D view, keyboard); they talk through the context's bus (see context.js), never directly.

import { createContext } from "./context.js";
import { ControllerPanel } from "./controller.js";
import { toast } from "./dom.js";
import { IdentifyPanel } from "./identify.js";
import { bindEstopKey } from "./keyboard.js";
import { LeasePanel } from "./lease.js";
import { LecturerPanel } from "./lecturer.js";
import { LivePanel } from "./live.js";
import { MapsPanel } from "./maps.js";
import { ModelPanel } from "./model.js";
import { OverlayPanel } from "./overlay.js";
import { FramePacer, VIEW_FPS_MAX } from "./pacer.js";
import { QueuePanel } from "./queue.js";
import { ReferencePanel } from "./reference.js";
import { ReplayPanel } from "./replay.js";
import { RunPanel } from "./run.js";
import { RunsPanel } from "./runs.js";
import { loadSchema } from "./schema.js";
import { StatePoller } from "./status.js";
import { View3dPanel } from "./view3d.js";

const params = new URLSearchParams(location.search);
// ?fps=N caps the chart frame rate (a weak laptop, or a machine that also runs the rig).
const maxFps = Math.max(1, Number(params.get("fps")) || 1000);
// ?view_fps=N fixes the 3D view's frame-rate cap; without it the cap adapts (see pacer.js).
const viewFps = Number(params.get("view_fps"));
const pacer = viewFps > 0 ? new FramePacer({ fps: Math.min(viewFps, VIEW_FPS_MAX), adaptive: false }) : new FramePacer();

const ctx = createContext();
const { api, bus, state, explain } = ctx;

const live = new LivePanel(ctx, { maxFps, pacer });
const queue = new QueuePanel(ctx); // the class queue; the lease panel follows its answers
const lease = new LeasePanel(ctx);
const lecturer = new LecturerPanel(ctx);
const controller = new ControllerPanel(ctx);
const reference = new ReferencePanel(ctx);
const runPanel = new RunPanel(ctx, { beforeRun: () => reference.apply() });
const runs = new RunsPanel(ctx);
const model = new ModelPanel(ctx);
const overlay = new OverlayPanel(ctx);
const replay = new ReplayPanel(ctx, { columns: () => live.chartKeys() }); // before the 3D view: its view tag
const view3d = new View3dPanel(ctx, { pacer, pageFps: () => live.stats.pageFps });
const identify = new IdentifyPanel(ctx);
const maps = new MapsPanel(ctx);
const poller = new StatePoller(ctx);

// For tests and for the curious (window.flexlab in the browser's console).
window.flexlab = {
  state,
  stats: live.stats,
  pacer,
  ring: live.ring,
  panels: { live, queue, lecturer, lease, controller, reference, run: runPanel, runs, model, view3d, overlay, replay, identify, maps },
  maps: () => maps.snapshot(),
  replay: () => replay.status(),
  overlay: () => overlay.snapshot(),
  bus,
  valueAt: (field, t) => live.valueAt(field, t),
  maxAbs: (field) => live.maxAbs(field),
  drawMsMedian: () => live.drawMsMedian(),
};

// The rig's bus (stream.js, bus.js): its state, events and pose reach the panels like a poll's.
const BUS_EVENTS = { state: "state", events: "bus-event", scene: "pose" };
window.addEventListener("flexlab-bus", (e) => bus.emit(BUS_EVENTS[e.detail.stream], e.detail.message));

/** What the server offers beyond the basics, from its OpenAPI document. */
function capabilities(openapi) {
  const reset = openapi.paths["/api/reset"]?.post;
  const body = reset?.requestBody?.content?.["application/json"]?.schema;
  const resolved = body?.$ref ? openapi.components.schemas[body.$ref.split("/").pop()] : body;
  const variants = resolved?.anyOf || [resolved];
  const hasRig = variants.some((v) => {
    const s = v?.$ref ? openapi.components.schemas[v.$ref.split("/").pop()] : v;
    return Boolean(s?.properties?.rig);
  });
  return { home: Boolean(openapi.paths["/api/home"]?.post), resetRig: hasRig };
}

async function loadControls() {
  try {
    await controller.load();
  } catch (err) {
    toast(explain(err));
  }
  try {
    await reference.load();
  } catch (err) {
    toast(explain(err));
  }
}

async function main() {
  document.body.classList.add("viewer");
  bindEstopKey(() => runPanel.estop());
  lease.show(null, false);
  runPanel.updateButtons();
  bus.on("lease-claimed", loadControls);
  try {
    const [schema, openapi] = await Promise.all([loadSchema(api), api.get("/openapi.json", { auth: false })]);
    state.schema = schema;
    state.capabilities = capabilities(openapi);
    reference.setSchema(openapi);
  } catch (err) {
    toast(`The console cannot start: ${explain(err)}`);
    return;
  }
  live.start(state.schema);
  runPanel.updateButtons();
  await lecturer.restore(); // before the first queue answer: it is asked with the lecturer token
  await queue.start();
  await Promise.all([loadControls(), model.load(), runs.load(), poller.start()]);
  maps.load().catch((err) => toast(explain(err)));
  replay.start();
  window.addEventListener("resize", () => {
    if (runs.plot.series.length) runs.plot.draw();
    model.plot.draw();
  });
  document.body.dataset.ready = "1";
  // The 3D view last: its client is the heaviest part of the page to start.
  view3d.restore();
}

main();
