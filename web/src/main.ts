// The Digital Clay page: wires the WebSocket, the 3D view, the panels and the plots.

import { apiUrl, call, Link, type Hello, type Telemetry } from "./api";
import { PinPlots } from "./plots";
import { PinScene, type ColourBy } from "./scene";

/** Fingertip depth per pixel of downward drag, mm, and its limit (the server's). */
const DEPTH_MM_PER_PX = 0.05;
const MAX_DEPTH_MM = 20;
/** Fastest rate at which a drag sends presses, Hz. */
const PRESS_RATE_HZ = 30;

const $ = <T extends HTMLElement = HTMLElement>(id: string) => document.getElementById(id) as T;

let scene: PinScene | null = null;
let plots: PinPlots | null = null;
let device: Hello["device"] | null = null;
let latest: Telemetry | null = null;
let selected = 0;
let press: { index: number; depthMm: number; sentAt: number; pending: boolean } | null = null;
let choices: Record<"mode" | "material", { name: string; description: string }[]> = { mode: [], material: [] };

function showMessage(text: string): void {
  $("message").textContent = text;
  if (text) setTimeout(() => { if ($("message").textContent === text) $("message").textContent = ""; }, 6000);
}

function pinXY(index: number): [number, number] {
  const cols = device!.cols;
  return [index % cols, Math.floor(index / cols)];
}

function select(index: number): void {
  selected = index;
  if (scene) scene.selected = index;
  const [x, y] = pinXY(index);
  $("selected-pin").textContent = `(${x}, ${y})`;
  plots?.clear();
  link.send({ type: "subscribe", rate_hz: 30, x, y, observer: $<HTMLSelectElement>("observer").value || "ekf" });
}

function sendPress(): void {
  if (!press) return;
  const [x, y] = pinXY(press.index);
  link.send({ type: "press", x, y, depth_mm: press.depthMm });
  press.sentAt = performance.now();
  press.pending = false;
}

const link = new Link({
  hello(hello) {
    device = hello.device;
    $("device-name").textContent = `${hello.device.name} · ${hello.device.cols}×${hello.device.rows}` +
      (hello.device.simulated ? " (simulated)" : "");
    fillChoices("mode", hello.modes);
    fillChoices("material", hello.materials);
    choices = { mode: hello.modes, material: hello.materials };
    fillChoices("observer", hello.observers.map((name) => ({ name, description: `${name.toUpperCase()} force observer` })));
    if (!scene) {
      scene = new PinScene($("view"), hello.device, {
        start(index) {
          if (!device!.simulated) return showMessage("the finger is simulated: there is none on hardware");
          select(index);
          press = { index, depthMm: 0, sentAt: 0, pending: true };
          sendPress();
        },
        move(depthPx) {
          if (!press) return;
          press.depthMm = Math.min(depthPx * DEPTH_MM_PER_PX, MAX_DEPTH_MM);
          press.pending = true;
          if (performance.now() - press.sentAt > 1000 / PRESS_RATE_HZ) sendPress();
        },
        end() {
          press = null;
          link.send({ type: "release" });
        },
      });
      plots = new PinPlots($("plots"));
      exposeForTests();
    }
    select(selected);
  },
  telemetry(t) {
    latest = t;
    if (press?.pending && performance.now() - press.sentAt > 1000 / PRESS_RATE_HZ) sendPress();
    scene?.update(t);
    plots?.push(t);
    showTelemetry(t);
  },
  error(e) {
    showMessage(`${e.error}: ${e.message}`);
  },
  status(connected) {
    $("link").textContent = connected ? "connected" : "disconnected";
    $("link").className = connected ? "up" : "down";
  },
});

function fillChoices(id: string, choices: { name: string; description: string }[]): void {
  const el = $<HTMLSelectElement>(id);
  const current = el.value;
  el.replaceChildren(...choices.map((c) => new Option(c.name, c.name)));
  if (current) el.value = current;
  el.title = choices.map((c) => `${c.name}: ${c.description}`).join("\n");
}

function fmt(v: number | null | undefined, digits = 2): string {
  return v === null || v === undefined ? "–" : v.toFixed(digits);
}

function showTelemetry(t: Telemetry): void {
  const p = t.pin;
  const touching = t.contact[p.x + device!.cols * p.y];
  const lines = [
    `pin (${p.x}, ${p.y})   height ${fmt(p.height_mm)} mm   target ${fmt(p.target_mm)} mm`,
    `force estimate (${t.observer.toUpperCase()}) ${fmt(p.force_n)} N${p.force_valid ? "" : " (not valid)"}` +
      (p.true_force_n !== null ? `   true ${fmt(p.true_force_n)} N` : ""),
    (touching ? "CONTACT" : "no contact") + (t.hot_area[p.x + device!.cols * p.y] ? "   hot area" : ""),
  ];
  if (t.finger) lines.push(`finger pressing ${t.finger.depth_mm.toFixed(1)} mm on ${t.finger.pins.length} pin(s)`);
  const readout = $("readout");
  readout.textContent = lines.join("\n");
  readout.classList.toggle("contact", touching);
  readout.dataset.forceN = String(p.true_force_n ?? p.force_n);
  readout.dataset.contact = String(touching);

  $("h-time").textContent = `${t.time_s.toFixed(2)} s`;
  $("h-rate").textContent = `${t.loop.rate_hz.toFixed(0)} / ${t.loop.nominal_rate_hz.toFixed(0)} Hz`;
  $("h-overruns").textContent = `${t.loop.overruns} / ${t.loop.skipped}`;
  $("h-faults").textContent = String(t.loop.faults);
  $("h-supply").textContent = `${t.supply_psi.toFixed(1)} psi`;
  $("h-busy").textContent = t.busy ? "under way" : "idle";
  const modeEl = $<HTMLSelectElement>("mode");
  if (document.activeElement !== modeEl) modeEl.value = t.mode;
  const describe = (kind: "mode" | "material", name: string) => choices[kind].find((c) => c.name === name)?.description ?? "";
  $("mode-help").textContent = `${describe("mode", t.mode)}. ${describe("material", t.material)}.`;

  const r = t.recording;
  $<HTMLButtonElement>("record-start").disabled = r.active;
  $<HTMLButtonElement>("record-stop").disabled = !r.active;
  $("record-status").textContent = r.active ? `recording ${r.seconds.toFixed(1)} s of at most ${r.limit_s} s`
    : r.available ? `last recording ${r.seconds.toFixed(1)} s` : "not recording";
  $("record-download").hidden = !r.available || r.active;
}

async function run(action: () => Promise<unknown>): Promise<void> {
  try {
    await action();
  } catch (e) {
    showMessage(String((e as Error).message ?? e));
  }
}

$("mode").addEventListener("change", (e) => run(() => call("PUT", "/api/mode", { mode: (e.target as HTMLSelectElement).value })));
$("material").addEventListener("change", (e) =>
  run(() => call("PUT", "/api/material", { material: (e.target as HTMLSelectElement).value })));
$("show-primitive").addEventListener("click", () =>
  run(() => call("POST", "/api/shape/primitive", { name: $<HTMLSelectElement>("primitive").value })));
const COLOUR_LEGENDS: Record<ColourBy, string> = {
  height: "blue at the bottom stop → yellow at full stroke",
  force: "grey 0 N → red 3 N (true force in simulation, else the estimate)",
  contact: "orange: in contact",
  hot: "magenta: in the hot area (held by the surface level)",
};
function setColourBy(by: ColourBy): void {
  if (scene) scene.colourBy = by;
  $("colour-legend").textContent = COLOUR_LEGENDS[by];
}
$("observer").addEventListener("change", () => select(selected));
$("colour-by").addEventListener("change", (e) => setColourBy((e.target as HTMLSelectElement).value as ColourBy));
setColourBy("height");
for (const [id, path] of [["image-file", "/api/shape/image"], ["stl-file", "/api/shape/stl"]] as const) {
  $<HTMLInputElement>(id).addEventListener("change", (e) => {
    const file = (e.target as HTMLInputElement).files?.[0];
    if (file) run(() => call("POST", path, file, file.type || "application/octet-stream"));
  });
}
$<HTMLAnchorElement>("save-target").href = apiUrl("/api/shape.stl", { source: "target" });
$<HTMLAnchorElement>("save-measured").href = apiUrl("/api/shape.stl", { source: "measured" });
$<HTMLAnchorElement>("record-download").href = apiUrl("/api/recording.parquet");
$("record-start").addEventListener("click", () => run(() => call("POST", "/api/recording/start")));
$("record-stop").addEventListener("click", () => run(() => call("POST", "/api/recording/stop")));

/** Hooks for the browser tests: what is drawn, where a pin is on screen. */
function exposeForTests(): void {
  (window as any).digitalClay = {
    pinCount: () => scene?.count ?? 0,
    renderedHeightsMm: () => scene?.renderedHeightsMm() ?? [],
    pinScreenPosition: (i: number) => scene?.pinScreenPosition(i),
    renderedTargetsMm: () => scene?.renderedTargetsMm() ?? [],
    renderedColours: () => scene?.renderedColours() ?? [],
    latest: () => latest,
  };
}
