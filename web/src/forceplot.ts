// The force–displacement plot of a finger press: the finger's force against the pressed pin's
// depth below its shape, for the press under way (or the last one, with its lift), drawn on a
// canvas with the same look as the time plots: labelled round ticks, units on both axes.

import type { Telemetry } from "./api";
import { axisRange, decimals, ticks } from "./plots";

const HEIGHT_PX = 230;
/** Device time the plot keeps recording after the finger lifts, s (the pin's way back). */
const AFTER_LIFT_S = 1.0;
/** Most points kept (a long press keeps its latest). */
const MAX_POINTS = 6000;
const MARGIN = { left: 58, right: 12, top: 10, bottom: 44 };
const AXIS = "#aab";
const GRID = "#2a2f38";

export const SERIES = [
  { key: "trueF", label: "finger (true, sim)", colour: "#adb5bd" },
  { key: "est", label: "estimate", colour: "#e03131" },
] as const;

interface Point {
  depth: number;
  trueF: number | null;
  est: number;
  /** Device time, s, and whether the finger was on the pin. */
  t: number;
  pressing: boolean;
}

/** A press is settled when the mean depth of the first and of the second half of its last
 * {@link SETTLED_S} differ by less than this, mm (single readings step by the sensor's 0.25 mm
 * count; the page gets some 15–30 frames a second). */
const SETTLED_MM = 0.2;
const SETTLED_S = 1.0;
/** …and its force (the true one where the twin gives it, else the estimate) by less than this,
 * N: a push still ramping up may hold a sealed pin still for a second, at a depth that says
 * nothing of the material. */
const SETTLED_N = 0.05;
/** Shallowest settled depth a stiffness is read at, mm (a sensor count is 0.25 mm). */
const STIFFNESS_MIN_DEPTH_MM = 0.5;

/** The stiffness a settled press shows: its force over its depth (the secant from the shape),
 * N/m, from the true force (simulation) and from the estimate; null until the press is settled. */
export interface Stiffness {
  depth_mm: number;
  true_n_per_m: number | null;
  estimate_n_per_m: number;
}

export class ForceDepthPlot {
  private canvas = document.createElement("canvas");
  private status = document.createElement("div");
  private legend = document.createElement("div");
  private points: Point[] = [];
  /** Whether frames were pushed since the last {@link show}. */
  private stale = false;
  private pin: [number, number] | null = null;
  private pressing = false;
  private until: number | null = null;
  private finger: Telemetry["finger"] = null;
  private observer = "ekf";
  private xRange: [number, number] = [0, 2];
  private yRange: [number, number] = [0, 0.5];
  private xTicks: string[] = [];
  private yTicks: string[] = [];
  private lastDepth: number | null = null;
  /** Whether a shape is on display (the device not stopped). */
  private displayed = true;
  /** The selected pin while the finger presses it with no shape on display, else null. */
  private unrecordedPress: [number, number] | null = null;

  constructor(private container: HTMLElement) {
    const title = document.createElement("div");
    title.className = "u-title";
    title.textContent = "Force against depth, N";
    this.legend.className = "fd-legend";
    this.status.className = "fd-status";
    this.status.id = "fd-status";
    container.append(title, this.canvas, this.legend, this.status);
    this.canvas.style.width = "100%";
    this.canvas.style.height = `${HEIGHT_PX}px`;
    new ResizeObserver(() => this.draw()).observe(container);
    this.showLegend();
    this.draw();
  }

  /** Forget the press shown (another pin was selected, or Clear). */
  clear(): void {
    this.points = [];
    this.pin = null;
    this.pressing = false;
    this.until = null;
    this.draw();
  }

  /** Take one frame: a press on the followed pin starts a new record; it goes on for a second after the lift. */
  push(t: Telemetry): void {
    const p = t.pin;
    const f = t.finger;
    this.finger = f;
    this.observer = t.observer;
    // With the device stopped no shape is on display: there is nothing to be below, so nothing
    // is recorded (the last record stays), and a shape shown again starts a new one.
    const wasDisplayed = this.displayed;
    this.displayed = t.mode !== "off";
    const onPin = f !== null && f.pins[0][0] === p.x && f.pins[0][1] === p.y;
    this.unrecordedPress = onPin && !this.displayed ? [p.x, p.y] : null;
    const same = this.pin !== null && this.pin[0] === p.x && this.pin[1] === p.y;
    if (onPin && this.displayed && (!this.pressing || !same || !wasDisplayed)) {
      this.points = [];
      this.pin = [p.x, p.y];
      this.pressing = true;
      this.until = null;
    } else if (this.pressing && (!onPin || !this.displayed)) {
      this.pressing = false;
      this.until = t.time_s + AFTER_LIFT_S;
    }
    this.lastDepth = (same || onPin) && this.displayed ? p.shape_mm - p.height_mm : null;
    const recording = this.displayed && this.pin !== null && (onPin || (same && this.until !== null && t.time_s <= this.until));
    if (recording) {
      this.points.push({ depth: p.shape_mm - p.height_mm, trueF: p.true_force_n, est: p.force_n, t: t.time_s, pressing: onPin });
      if (this.points.length > MAX_POINTS) this.points.splice(0, this.points.length - MAX_POINTS);
    }
    this.stale = true;
  }

  /** Show what was pushed since the last call (once per animation frame). */
  show(): void {
    if (!this.stale) return;
    this.stale = false;
    this.showStatus();
    this.draw();
  }

  /** The settled press's stiffness ({@link Stiffness}), or null while it moves or is shallow. */
  stiffness(): Stiffness | null {
    const pressed = this.points.filter((p) => p.pressing);
    if (!pressed.length) return null;
    const end = pressed[pressed.length - 1].t;
    const recent = pressed.filter((p) => p.t >= end - SETTLED_S);
    if (recent.length < 8 || end - recent[0].t < 0.8 * SETTLED_S) return null;
    const depths = recent.map((p) => p.depth);
    const mean = (v: number[]) => v.reduce((a, b) => a + b, 0) / v.length;
    const half = Math.floor(depths.length / 2);
    if (Math.abs(mean(depths.slice(0, half)) - mean(depths.slice(half))) > SETTLED_MM) return null;
    const known = recent.every((p) => p.trueF !== null);
    const pushes = recent.map((p) => (known ? p.trueF! : p.est));
    if (Math.abs(mean(pushes.slice(0, half)) - mean(pushes.slice(half))) > SETTLED_N) return null;
    const depth = mean(depths);
    if (depth < STIFFNESS_MIN_DEPTH_MM) return null;
    const trues = recent.flatMap((p) => (p.trueF !== null ? [p.trueF] : []));
    return {
      depth_mm: depth,
      true_n_per_m: trues.length === recent.length ? (mean(trues) / depth) * 1e3 : null,
      estimate_n_per_m: (mean(recent.map((p) => p.est)) / depth) * 1e3,
    };
  }

  private showLegend(): void {
    this.legend.replaceChildren(...SERIES.map((s) => {
      const item = document.createElement("span");
      const mark = document.createElement("span");
      mark.className = "fd-mark";
      mark.style.background = s.colour;
      item.append(mark, s.key === "est" ? `estimate (${this.observer.toUpperCase()})` : s.label);
      return item;
    }));
  }

  private showStatus(): void {
    const f = this.finger;
    const where = this.pin ? `pin (${this.pin[0]}, ${this.pin[1]})` : "";
    let text: string;
    let state: string;
    if (this.unrecordedPress) {
      const [x, y] = this.unrecordedPress;
      text = `pressing pin (${x}, ${y}) with no shape on display: no depth to measure`;
      state = "pressing";
    } else if (this.pressing && f) {
      const how = f.force_n !== null ? `pushing ${f.force_n.toFixed(2)} N` : `pressed ${(f.depth_mm ?? 0).toFixed(1)} mm`;
      const depth = this.lastDepth !== null ? ` · ${this.lastDepth.toFixed(2)} mm below its shape` : "";
      const k = this.stiffness();
      const stiff = k ? ` · settled: ${k.true_n_per_m !== null ? `${k.true_n_per_m.toFixed(0)} N/m true, ` : ""}` +
        `${k.estimate_n_per_m.toFixed(0)} N/m from the estimate` : "";
      text = `PRESSING ${where}: finger ${how}${depth}${stiff}`;
      state = "pressing";
    } else if (this.pin && this.points.length) {
      const depth = this.lastDepth !== null ? `: now ${this.lastDepth.toFixed(2)} mm below its shape`
        : this.displayed ? "" : ", no shape on display";
      text = `lifted from ${where}${depth} (the last press: ${this.points.length} samples)`;
      state = "lifted";
    } else {
      text = "no press yet: press the selected pin with the finger above (or drag it in the view)";
      state = "idle";
    }
    this.status.textContent = text;
    this.status.dataset.state = state;
    this.showLegend();
  }

  /** Redraw at the container's width. */
  draw(): void {
    const width = Math.max(this.container.clientWidth - 8, 240);
    const ratio = window.devicePixelRatio || 1;
    this.canvas.width = Math.round(width * ratio);
    this.canvas.height = Math.round(HEIGHT_PX * ratio);
    this.canvas.style.width = `${width}px`;
    const ctx = this.canvas.getContext("2d");
    if (!ctx) return;
    ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
    ctx.clearRect(0, 0, width, HEIGHT_PX);
    const depths = this.points.map((p) => p.depth);
    const forces = this.points.flatMap((p) => (p.trueF !== null ? [p.trueF, p.est] : [p.est]));
    const lo = (v: number[]) => (v.length ? Math.min(...v) : null);
    const hi = (v: number[]) => (v.length ? Math.max(...v) : null);
    // The shape (depth 0) and no force (0 N) stay on the axes, which start there unless the data
    // go clearly below (a pin a sensor step above its shape, an estimate's noise, do not).
    const from = (v: number | null, near: number) => (v === null || v > -near ? 0 : v);
    this.xRange = axisRange(from(lo(depths), 1), Math.max(hi(depths) ?? 0, 0), 2, 0);
    this.yRange = axisRange(from(lo(forces), 0.1), Math.max(hi(forces) ?? 0, 0), 0.5, 0);
    const [x0, x1] = this.xRange;
    const [y0, y1] = this.yRange;
    const left = MARGIN.left, right = width - MARGIN.right, top = MARGIN.top, bottom = HEIGHT_PX - MARGIN.bottom;
    const sx = (v: number) => left + ((v - x0) / (x1 - x0)) * (right - left);
    const sy = (v: number) => bottom - ((v - y0) / (y1 - y0)) * (bottom - top);

    ctx.font = "12px system-ui, sans-serif";
    ctx.lineWidth = 1;
    const label = (values: number[]) => {
      const d = values.length > 1 ? decimals(values[1] - values[0]) : 0;
      return values.map((v) => v.toFixed(d));
    };
    const xs = ticks(x0, x1), ys = ticks(y0, y1);
    this.xTicks = label(xs);
    this.yTicks = label(ys);
    ctx.strokeStyle = GRID;
    ctx.fillStyle = AXIS;
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    xs.forEach((v, k) => {
      ctx.beginPath();
      ctx.moveTo(sx(v), top);
      ctx.lineTo(sx(v), bottom);
      ctx.stroke();
      ctx.fillText(this.xTicks[k], sx(v), bottom + 6);
    });
    ctx.textAlign = "right";
    ctx.textBaseline = "middle";
    ys.forEach((v, k) => {
      ctx.beginPath();
      ctx.moveTo(left, sy(v));
      ctx.lineTo(right, sy(v));
      ctx.stroke();
      ctx.fillText(this.yTicks[k], left - 6, sy(v));
    });
    // Zero lines a little brighter: the shape and no force.
    ctx.strokeStyle = "#4a5160";
    if (x0 <= 0 && 0 <= x1) {
      ctx.beginPath();
      ctx.moveTo(sx(0), top);
      ctx.lineTo(sx(0), bottom);
      ctx.stroke();
    }
    if (y0 <= 0 && 0 <= y1) {
      ctx.beginPath();
      ctx.moveTo(left, sy(0));
      ctx.lineTo(right, sy(0));
      ctx.stroke();
    }
    ctx.fillStyle = AXIS;
    ctx.textAlign = "center";
    ctx.textBaseline = "alphabetic";
    ctx.font = "13px system-ui, sans-serif";
    ctx.fillText("depth below the shape, mm (down →)", (left + right) / 2, HEIGHT_PX - 6);
    ctx.save();
    ctx.translate(14, (top + bottom) / 2);
    ctx.rotate(-Math.PI / 2);
    ctx.fillText("N", 0, 0);
    ctx.restore();

    for (const s of SERIES) {
      const pts = this.points.filter((p) => p[s.key] !== null);
      if (!pts.length) continue;
      ctx.strokeStyle = s.colour;
      ctx.lineWidth = 1.5;
      ctx.beginPath();
      pts.forEach((p, k) => (k ? ctx.lineTo(sx(p.depth), sy(p[s.key] as number)) : ctx.moveTo(sx(p.depth), sy(p[s.key] as number))));
      ctx.stroke();
      const last = pts[pts.length - 1];
      ctx.fillStyle = s.colour;
      ctx.beginPath();
      ctx.arc(sx(last.depth), sy(last[s.key] as number), 3.5, 0, 2 * Math.PI);
      ctx.fill();
    }
    if (!this.points.length) {
      ctx.fillStyle = "#6b7385";
      ctx.textAlign = "center";
      ctx.fillText("no press yet", (left + right) / 2, (top + bottom) / 2);
    }
  }

  /** What the plot shows (for tests): its points, axes, tick labels and state. */
  state(): object {
    const last = this.points[this.points.length - 1] ?? null;
    return {
      points: this.points.length, pin: this.pin, pressing: this.pressing, xRange: this.xRange, yRange: this.yRange,
      xTicks: this.xTicks, yTicks: this.yTicks, xLabel: "depth below the shape, mm", yLabel: "N", last,
      maxDepth: this.points.length ? Math.max(...this.points.map((p) => p.depth)) : null,
      maxTrueForce: this.points.length ? Math.max(...this.points.map((p) => p.trueF ?? -Infinity)) : null,
      status: this.status.textContent,
      stiffness: this.stiffness(),
    };
  }
}
