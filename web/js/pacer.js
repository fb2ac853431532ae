// Frame pacing of the embedded 3D view, so that it never starves the strip charts.
//
// The viser client and the console share one renderer thread (same-origin iframe). Viser keeps
// drawing at the display rate for a moment after every scene update, so at the server's 30
// updates/s it never rests. On a GPU that costs nothing; on a computer without one (software
// WebGL) a frame of the 3D view takes tens of milliseconds, every chart frame waits for it,
// and the charts fall to the 3D view's rate (about 12 frames/s on the test machine). The pacer
// lets the 3D view draw at most `fps` frames per second and adapts `fps` once a second to the
// page's frame rate (the rate the charts can draw at, whatever cap ?fps= puts on them): it
// backs off multiplicatively while the page is below its goal and creeps back up while there
// is room to spare (AIMD, as TCP shares a link). On a fast machine it stays at the display
// rate and changes nothing.

export const CHART_GOAL_FPS = 30; // the page's (so the charts') frame-rate goal (issue 6)
export const VIEW_FPS_MIN = 5; // the 3D view never drops below this
export const VIEW_FPS_MAX = 60;

/**
 * The next 3D frame-rate cap [frames/s] from the current one and the page's measured frame
 * rate. Backs off below the goal plus a margin (so that it settles above the goal), creeps up
 * well above it, holds in between. Pure, so that the policy can be tested on its own.
 */
export function nextViewFps(current, pageFps) {
  if (pageFps < CHART_GOAL_FPS + 2) return Math.max(VIEW_FPS_MIN, Math.floor(current * 0.8));
  // With much room (a GPU, after a slow start) come back quickly; near the goal, gently.
  if (pageFps >= 50) return Math.min(VIEW_FPS_MAX, current + 5);
  if (pageFps > CHART_GOAL_FPS + 10) return Math.min(VIEW_FPS_MAX, current + 1);
  return current;
}

/** Gates a window's requestAnimationFrame so that its callbacks run at most `fps` times/s. */
export class FramePacer {
  constructor({ fps = VIEW_FPS_MAX, adaptive = true } = {}) {
    this.fps = fps;
    this.adaptive = adaptive;
    this.frames = 0; // frames let through
    this.win = null;
  }

  /** Wrap `win.requestAnimationFrame` (a same-origin frame's window). False if not allowed. */
  attach(win) {
    let native;
    try {
      native = win.requestAnimationFrame.bind(win);
    } catch {
      return false; // cross-origin or gone: leave the view unpaced
    }
    const queue = [];
    let last = -Infinity;
    let scheduled = false;
    const schedule = () => {
      if (!scheduled && queue.length) {
        scheduled = true;
        native(tick);
      }
    };
    const tick = (now) => {
      scheduled = false;
      if (!queue.length) return; // all cancelled meanwhile
      // A little slack (2 ms) so that a cap equal to the display rate drops no frame.
      if (now - last < 1000 / this.fps - 2) {
        schedule();
        return;
      }
      last = now;
      this.frames += 1;
      for (const cb of queue.splice(0)) {
        try {
          cb(now);
        } catch (err) {
          win.reportError?.(err);
        }
      }
      schedule();
    };
    let nextId = 1;
    const ids = new Map();
    win.requestAnimationFrame = (cb) => {
      const id = nextId++;
      const entry = (now) => {
        ids.delete(id);
        cb(now);
      };
      ids.set(id, entry);
      queue.push(entry);
      schedule();
      return id;
    };
    win.cancelAnimationFrame = (id) => {
      const entry = ids.get(id);
      if (!entry) return;
      ids.delete(id);
      const i = queue.indexOf(entry);
      if (i >= 0) queue.splice(i, 1);
    };
    this.win = win;
    return true;
  }

  /** Feed the page's frame rate once a second; returns the (possibly new) cap. */
  adapt(pageFps) {
    if (this.adaptive) this.fps = nextViewFps(this.fps, pageFps);
    return this.fps;
  }
}
