// Live plots of the selected pin: height and target, velocity estimate, force estimate and
// true force, supply pressure — the last WINDOW_S seconds of device time.
//
// Each y axis has a minimum span, so that a pin at rest shows its sensor's 0.25 mm steps as
// the small steps they are rather than as a full-height square wave, and at least three
// labelled ticks at round values, with the unit on the axis.

import uPlot from "uplot";
import "uplot/dist/uPlot.min.css";
import type { Telemetry } from "./api";

const WINDOW_S = 10;
/** Time between two frames, s, beyond which a plot's lines break (the page asks for 30/s). */
const GAP_S = 0.25;
const PLOT_HEIGHT_PX = 165;
/** Most ticks on a y axis (at least three are always drawn). */
const MAX_TICKS = 7;

interface SeriesSpec {
  label: string;
  colour: string;
  /** Dash pattern, px (a solid line without). */
  dash?: number[];
  pick(t: Telemetry): number | null;
}

interface ChartSpec {
  title: string;
  /** Unit written on the y axis. */
  unit: string;
  /** Smallest span of the y axis, in the unit. */
  minSpan: number;
  /** Lowest value the axis starts at when the data allow (heights and pressures are not negative). */
  floor?: number;
  series: SeriesSpec[];
}

const CHARTS: ChartSpec[] = [
  {
    title: "Height",
    unit: "mm",
    minSpan: 2,
    floor: 0,
    series: [
      { label: "measured", colour: "#f2c14e", pick: (t) => t.pin.height_mm },
      { label: "target", colour: "#8ecae6", pick: (t) => t.pin.target_mm },
    ],
  },
  {
    title: "Velocity estimate",
    unit: "mm/s",
    minSpan: 10,
    series: [{ label: "estimate", colour: "#90be6d", pick: (t) => t.pin.velocity_mm_s }],
  },
  {
    title: "Force",
    unit: "N",
    minSpan: 0.5,
    series: [
      { label: "estimate", colour: "#e03131", pick: (t) => t.pin.force_n },
      { label: "true (sim)", colour: "#adb5bd", pick: (t) => t.pin.true_force_n },
    ],
  },
  {
    title: "Supply pressure",
    unit: "psi",
    minSpan: 1,
    floor: 0,
    series: [
      { label: "line", colour: "#74c0fc", pick: (t) => t.supply_psi },
      { label: "setpoint", colour: "#f783ac", dash: [6, 4], pick: (t) => t.supply_target_psi },
    ],
  },
];

/** Round steps: 1, 2, 2.5, 5 × 10^k (neighbours at most 2× apart). */
function niceSteps(span: number): number[] {
  const k = Math.floor(Math.log10(span)) - 2;
  const out: number[] = [];
  for (let e = k; e <= k + 3; e++) for (const m of [1, 2, 2.5, 5]) out.push(m * 10 ** e);
  return out;
}

/** The tick step for an axis from `min` to `max`: the smallest round step giving at most
 * MAX_TICKS − 1 intervals, which (steps being at most 2× apart) gives at least three ticks. */
export function tickStep(min: number, max: number): number {
  const span = max - min;
  return niceSteps(span).find((s) => span / s <= MAX_TICKS - 1) ?? span;
}

/** Ticks at multiples of the step within [min, max]. */
export function ticks(min: number, max: number): number[] {
  const step = tickStep(min, max);
  const out: number[] = [];
  for (let v = Math.ceil(min / step - 1e-9) * step; v <= max + step * 1e-9; v += step) out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
  return out;
}

/** Decimals that show a step exactly. */
export function decimals(step: number): number {
  for (let d = 0; d < 6; d++) if (Math.abs(Math.round(step * 10 ** d) - step * 10 ** d) < 1e-6) return d;
  return 6;
}

/** Axis range for data from `lo` to `hi`: at least `minSpan` wide, a little padding, ends on ticks. */
export function axisRange(lo: number | null, hi: number | null, minSpan: number, floor?: number): [number, number] {
  if (lo === null || hi === null || !Number.isFinite(lo) || !Number.isFinite(hi)) {
    lo = floor ?? -minSpan / 2;
    hi = lo + minSpan;
  }
  let min: number, max: number;
  if (hi - lo < minSpan) {
    const mid = (lo + hi) / 2;
    min = mid - minSpan / 2;
    max = mid + minSpan / 2;
  } else {
    const pad = 0.06 * (hi - lo);
    min = lo - pad;
    max = hi + pad;
  }
  if (floor !== undefined && min < floor && lo >= floor) {
    max += floor - min;
    min = floor;
  }
  // End on ticks: snap to the step, and again if the snapped range asks for another step.
  let step = tickStep(min, max);
  for (let pass = 0; pass < 3; pass++) {
    const snapped: [number, number] = [Math.floor(min / step + 1e-9) * step, Math.ceil(max / step - 1e-9) * step];
    const again = tickStep(snapped[0], snapped[1]);
    if (again === step || pass === 2) return snapped;
    step = again;
  }
  return [min, max];
}

export class PinPlots {
  private charts: uPlot[] = [];
  private data: (number | null)[][][] = [];
  /** Whether frames were pushed since the last draw. */
  private stale = false;

  constructor(container: HTMLElement) {
    CHARTS.forEach((spec, c) => {
      const box = document.createElement("div");
      box.className = "plot";
      container.appendChild(box);
      const last = c === CHARTS.length - 1;
      const opts: uPlot.Options = {
        title: `${spec.title}, ${spec.unit}`,
        width: Math.max(container.clientWidth - 8, 240),
        height: PLOT_HEIGHT_PX,
        legend: { show: true, live: false },
        cursor: { show: false },
        scales: {
          x: { time: false },
          y: { range: (_u, lo, hi) => axisRange(lo, hi, spec.minSpan, spec.floor) },
        },
        axes: [
          // Every time axis says its unit on its ticks; the last plot names the clock too.
          { stroke: "#aab", grid: { stroke: "#2a2f38" }, label: last ? "device time" : undefined,
            size: last ? 44 : 28, labelSize: 18,
            values: (_u, splits) => {
              const d = splits.length > 1 ? decimals(splits[1] - splits[0]) : 0;
              return splits.map((v) => `${v.toFixed(d)} s`);
            } },
          { stroke: "#aab", grid: { stroke: "#2a2f38" }, size: 58, label: spec.unit, labelSize: 16, gap: 4,
            splits: (_u, _i, min, max) => ticks(min, max),
            values: (_u, splits) => {
              const d = splits.length > 1 ? decimals(splits[1] - splits[0]) : 0;
              return splits.map((v) => v.toFixed(d));
            } },
        ],
        series: [{ label: "t, s" }, ...spec.series.map((s) => ({ label: s.label, stroke: s.colour, width: 1.5, spanGaps: false,
                                                                     ...(s.dash ? { dash: s.dash } : {}) }))],
      };
      const data = [[], ...spec.series.map(() => [])] as (number | null)[][];
      this.data.push(data);
      this.charts.push(new uPlot(opts, data as uPlot.AlignedData, box));
    });
    new ResizeObserver(() => {
      const width = Math.max(container.clientWidth - 8, 240);
      for (const chart of this.charts) chart.setSize({ width, height: PLOT_HEIGHT_PX });
    }).observe(container);
  }

  /** Name the velocity estimator on its plot (the device's hello says which). */
  setVelocityEstimator(name: string | null | undefined): void {
    const c = CHARTS.findIndex((spec) => spec.title === "Velocity estimate");
    const title = this.charts[c]?.root.querySelector(".u-title");
    if (title) title.textContent = `Velocity estimate${name ? ` (${name.toUpperCase()})` : ""}, ${CHARTS[c].unit}`;
  }

  /** Forget the history (another pin was selected). */
  clear(): void {
    for (const data of this.data) for (const column of data) column.length = 0;
    this.stale = true;
    this.draw(); // at once: no frame may come to draw it (a link down, a replay)
  }

  /** Append one frame (drawn by the next {@link draw}); after a gap in the frames (a page that
   * fell behind, a paused loop) the lines break rather than join across it. */
  push(t: Telemetry): void {
    // Device time that went back (a server restarted, a device reset) starts the history afresh.
    const times = this.data[0][0];
    if (times.length && t.time_s < (times[times.length - 1] as number)) this.clear();
    CHARTS.forEach((spec, c) => {
      const data = this.data[c];
      const last = data[0].length ? (data[0][data[0].length - 1] as number) : NaN;
      if (t.time_s - last > GAP_S) {
        data[0].push(0.5 * (last + t.time_s));
        for (let k = 1; k < data.length; k++) data[k].push(null);
      }
      data[0].push(t.time_s);
      spec.series.forEach((s, k) => data[k + 1].push(s.pick(t)));
      const cutoff = t.time_s - WINDOW_S;
      let drop = 0;
      while (drop < data[0].length && (data[0][drop] as number) < cutoff) drop++;
      if (drop > 0) for (const column of data) column.splice(0, drop);
    });
    this.stale = true;
  }

  /** Draw what was pushed since the last draw (once per animation frame, however many frames
   * came: drawing each of them would keep the page's input waiting behind its plots). */
  draw(): void {
    if (!this.stale) return;
    this.stale = false;
    this.charts.forEach((chart, c) => chart.setData(this.data[c] as uPlot.AlignedData));
  }

  /** The newest value of every series, by plot title and series label (for tests). */
  latest(): Record<string, Record<string, number | null>> {
    const out: Record<string, Record<string, number | null>> = {};
    CHARTS.forEach((spec, c) => {
      const data = this.data[c];
      const n = data[0].length;
      out[spec.title] = Object.fromEntries(spec.series.map((s, k) => [s.label, n ? data[k + 1][n - 1] : null]));
    });
    return out;
  }

  /** The first and last device time on the plots and the time axis drawn, s (for tests). */
  time(): { first: number | null; last: number | null; axis_min: number | null; axis_max: number | null } {
    const times = this.data[0][0] as number[];
    const x = this.charts[0].scales.x;
    return { first: times.length ? times[0] : null, last: times.length ? times[times.length - 1] : null,
             axis_min: x.min ?? null, axis_max: x.max ?? null };
  }

  /** What each plot's y axis shows: title, unit label, range and the tick labels drawn (for tests). */
  axes(): { title: string; label: string; min: number; max: number; ticks: string[] }[] {
    return this.charts.map((chart, c) => {
      const axis = chart.axes[1] as uPlot.Axis & { _values?: (string | null)[] };
      return {
        title: CHARTS[c].title,
        label: String(axis.label ?? ""),
        min: chart.scales.y.min ?? NaN,
        max: chart.scales.y.max ?? NaN,
        ticks: (axis._values ?? []).filter((v): v is string => v !== null && v !== ""),
      };
    });
  }
}
