// Events per second over the last second (frames drawn, frames received).

export class RateWindow {
  constructor() {
    this.times = [];
  }

  /** Count an event at `now` [ms]; returns how many fell within the last second. */
  tick(now) {
    this.times.push(now);
    while (this.times[0] < now - 1000) this.times.shift();
    return this.times.length;
  }
}
