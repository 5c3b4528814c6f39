// Live plots of the selected pin: height and target, velocity estimate, force estimate and
// true force, supply pressure — the last WINDOW_S seconds of device time.

import uPlot from "uplot";
import "uplot/dist/uPlot.min.css";
import type { Telemetry } from "./api";

const WINDOW_S = 10;
const PLOT_HEIGHT_PX = 140;

interface SeriesSpec {
  label: string;
  colour: string;
  pick(t: Telemetry): number | null;
}

interface ChartSpec {
  title: string;
  series: SeriesSpec[];
}

const CHARTS: ChartSpec[] = [
  {
    title: "Height, mm",
    series: [
      { label: "measured", colour: "#f2c14e", pick: (t) => t.pin.height_mm },
      { label: "target", colour: "#8ecae6", pick: (t) => t.pin.target_mm },
    ],
  },
  {
    title: "Velocity estimate, mm/s",
    series: [{ label: "estimate", colour: "#90be6d", pick: (t) => t.pin.velocity_mm_s }],
  },
  {
    title: "Force, N",
    series: [
      { label: "estimate", colour: "#e03131", pick: (t) => t.pin.force_n },
      { label: "true (sim)", colour: "#adb5bd", pick: (t) => t.pin.true_force_n },
    ],
  },
  {
    title: "Supply pressure, psi",
    series: [{ label: "supply", colour: "#74c0fc", pick: (t) => t.supply_psi }],
  },
];

export class PinPlots {
  private charts: uPlot[] = [];
  private data: (number | null)[][][] = [];

  constructor(container: HTMLElement) {
    for (const spec of CHARTS) {
      const box = document.createElement("div");
      box.className = "plot";
      container.appendChild(box);
      const opts: uPlot.Options = {
        title: spec.title,
        width: Math.max(container.clientWidth - 8, 240),
        height: PLOT_HEIGHT_PX,
        legend: { show: true, live: false },
        cursor: { show: false },
        scales: { x: { time: false } },
        axes: [
          { stroke: "#aab", grid: { stroke: "#2a2f38" }, label: "device time, s" },
          { stroke: "#aab", grid: { stroke: "#2a2f38" }, size: 48 },
        ],
        series: [{ label: "t, s" }, ...spec.series.map((s) => ({ label: s.label, stroke: s.colour, width: 1.5, spanGaps: false }))],
      };
      const data = [[], ...spec.series.map(() => [])] as (number | null)[][];
      this.data.push(data);
      this.charts.push(new uPlot(opts, data as uPlot.AlignedData, box));
    }
    new ResizeObserver(() => {
      const width = Math.max(container.clientWidth - 8, 240);
      for (const chart of this.charts) chart.setSize({ width, height: PLOT_HEIGHT_PX });
    }).observe(container);
  }

  /** Forget the history (another pin was selected). */
  clear(): void {
    for (const data of this.data) for (const column of data) column.length = 0;
  }

  /** Append one frame and redraw. */
  push(t: Telemetry): void {
    CHARTS.forEach((spec, c) => {
      const data = this.data[c];
      data[0].push(t.time_s);
      spec.series.forEach((s, k) => data[k + 1].push(s.pick(t)));
      const cutoff = t.time_s - WINDOW_S;
      let drop = 0;
      while (drop < data[0].length && (data[0][drop] as number) < cutoff) drop++;
      if (drop > 0) for (const column of data) column.splice(0, drop);
      this.charts[c].setData(data as uPlot.AlignedData);
    });
  }
}
