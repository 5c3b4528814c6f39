// The Digital Clay page: wires the WebSocket, the 3D and top views, the panels and the plots.

import { apiUrl, call, Link, type Hello, type LinkStatus, type ParamSpec, type PinArrays, type PrimitiveSpec, type RefreshProgress, type Telemetry } from "./api";
import { LinkPanel } from "./devicelink";
import { readNumber } from "./fields";
import { ForceDepthPlot } from "./forceplot";
import { HapticPanel } from "./haptics";
import { PinPlots } from "./plots";
import { TeleopPanel } from "./teleop";
import { Color } from "three";
import { FORCE_FULL_N, PALETTE, PIN_NUMBERS_MAX, PinScene, pinColour, type ColourBy } from "./scene";

/** Fingertip depth per pixel of downward drag, mm, and its limit (the server's). */
const DEPTH_MM_PER_PX = 0.05;
const MAX_DEPTH_MM = 20;
/** Fastest rate at which a drag (or the force slider) sends presses, Hz. */
const PRESS_RATE_HZ = 30;
/** Largest force the finger's slider offers, N (the server takes up to its limit). */
const SLIDER_MAX_N = 1.5;

const $ = <T extends HTMLElement = HTMLElement>(id: string) => document.getElementById(id) as T;

let scene: PinScene | null = null;
let plots: PinPlots | null = null;
let device: Hello["device"] | null = null;
let latest: Telemetry | null = null;
let selected = 0;
/** The finger this page presses with: to a depth (a drag in the rigid mode) or with a force (a drag
 * in the other haptic modes, or the finger panel's Press). */
let press: { index: number; kind: "depth" | "force"; depthMm: number; forceN: number; sentAt: number; pending: boolean } | null = null;
let fdPlot: ForceDepthPlot | null = null;
let teleop: TeleopPanel | null = null;
let modeChoices: { name: string; description: string }[] = [];
/** The server session the page last said hello to (a new one restarts the device's clock). */
let session: string | null = null;
let primitives: PrimitiveSpec[] = [];
let topView = false;
/** The top view's pins as DOM cells with their numbers (small arrays), or none (a canvas draws them). */
let topCells: HTMLElement[] = [];
/** Arrays up to this many pins get the top view's numbered cells; larger ones a canvas. */
const TOP_CELLS_MAX_PINS = 100;

/** A recording as frames (POST /api/replay), shown in the view instead of the live device. */
interface Replay {
  name: string;
  duration_s: number;
  time_s: number[];
  heights_mm: number[][];
  target_mm: (number | null)[][];
  force_n: number[][];
  contact: boolean[][];
  hot_area: boolean[][];
}
let replay: { data: Replay; frames: PinArrays[]; t: number; index: number; playing: boolean; last: number } | null = null;

/** A replay's frames as the pin arrays live frames have (NaN where there is no target). */
function replayFrames(r: Replay): PinArrays[] {
  return r.time_s.map((_, k) => {
    const force = Float64Array.from(r.force_n[k]);
    return {
      heights_mm: Float64Array.from(r.heights_mm[k]), target_mm: Float64Array.from(r.target_mm[k], (v) => v ?? NaN),
      velocity_mm_s: new Float64Array(force.length), force_n: force, true_force_n: force,
      contact: Uint8Array.from(r.contact[k], Number), hot_area: Uint8Array.from(r.hot_area[k], Number),
      force_valid: new Uint8Array(force.length), touch_sensed: new Uint8Array(force.length),
    };
  });
}

// --- messages ----------------------------------------------------------------------------

/** Show a message until it is dismissed or replaced by another; a `note` (a shape shown, with
 * something to know about it) is drawn as a warning rather than an error. */
function showMessage(text: string, note = false): void {
  $("message-text").textContent = text;
  $("message").classList.toggle("note", note);
  $("message").hidden = false;
}

function clearMessage(): void {
  $("message").hidden = true;
  $("message-text").textContent = "";
}

/** How each number field of the page is named in messages: its label, and the unit it is in. */
const FIELDS: Record<string, { name: string; unit: string; digits?: number }> = {
  "pin-height": { name: "height", unit: "mm" },
  "press-ramp": { name: "ramp", unit: "s" },
  "braille-raised": { name: "raised dot height", unit: "mm" },
  "brush-height": { name: "brush height", unit: "mm" },
  "anim-amplitude": { name: "amplitude", unit: "mm" },
  "anim-fps": { name: "frame rate", unit: "fps" },
  "supply-psi": { name: "setpoint", unit: "psi", digits: 2 },
  "image-low": { name: "black at", unit: "mm" },
  "image-high": { name: "white at", unit: "mm" },
  "stl-low": { name: "lowest at", unit: "mm" },
  "stl-high": { name: "top at", unit: "mm" },
  "stl-scale": { name: "scale", unit: "×" },
  "stl-offset": { name: "offset", unit: "mm" },
};

/** The number in the field `id`, read as {@link readNumber} reads it, named as {@link FIELDS} says. */
function numberOf(id: string): number {
  const f = FIELDS[id] ?? { name: id, unit: "" };
  return readNumber($<HTMLInputElement>(id), f.name, f.unit, f.digits);
}

/** `low` must be below `high` (two fields of a range, named by their labels). */
function ordered(lowId: string, highId: string): [number, number] {
  const low = numberOf(lowId), high = numberOf(highId);
  if (!(low < high)) {
    throw new Error(`${FIELDS[lowId].name} (${low} mm) must be below ${FIELDS[highId].name} (${high} mm)`);
  }
  return [low, high];
}

/** What a display answered: the pins it clipped to the stroke are said (with a hint for the
 * source), else the last message goes. The same for every source of a shape. */
function displayed(answer: any, subject: string, hint = ""): void {
  const clipped = Number(answer?.result?.clipped ?? 0);
  if (!(clipped > 0) || !device) {
    clearMessage();
    return;
  }
  const pins = device.rows * device.cols;
  showMessage(`Displayed ${subject} with ${clipped} of ${pins} pin${pins === 1 ? "" : "s"} clipped to the stroke ` +
              `(0–${device.stroke_mm.toFixed(0)} mm): the shape asks for heights the pins cannot reach.${hint ? ` ${hint}` : ""}`, true);
}

/** Send a shape (`request` returns the server's answer) and say what came of it: refused (the
 * error under `refused`) or shown ({@link displayed}). */
async function showShape(request: () => Promise<any>, refused: string, subject: string, hint = "",
                         undoable = true): Promise<boolean> {
  const before = displayedShape();
  let answer: any = null;
  const ok = await run(async () => {
    try {
      answer = await request();
    } catch (e) {
      const message = String((e as Error).message ?? e);
      // Heights outside the stroke are refused while the option is off: say how to clip them.
      throw new Error(!clipping() && /outside the stroke/.test(message) ? `${message}. ${CLIP_HINT}` : message);
    }
  }, refused);
  if (ok) {
    displayed(answer, subject, hint);
    if (undoable && before) {
      undoShapes.push(before);
      if (undoShapes.length > UNDO_DEPTH) undoShapes.shift();
    }
    showUndo();
  }
  return ok;
}

/** Display `heights` (mm, flat row-major) with the schedule chosen; the server's answer. */
function putShape(heights: number[]): Promise<any> {
  return call("PUT", "/api/shape", { heights_mm: heights, schedule: schedule(), clip: clipping() });
}

/** Whether heights outside the stroke are clipped to it (the shape panel's option, the same for
 * every source that can leave the stroke) rather than refused. */
function clipping(): boolean {
  return $<HTMLInputElement>("clip-stroke").checked;
}

/** How a refusal for heights outside the stroke goes on, while the page refuses them. */
const CLIP_HINT = 'Tick "clip heights to the stroke" to display it clipped.';

/** Shapes displayed before the latest displays (mm, flat row-major), newest last: what "Undo
 * last shape" puts back. */
const undoShapes: number[][] = [];
const UNDO_DEPTH = 20;

/** The shape on display now (mm, flat row-major; moulding included), or null when none is. */
function displayedShape(): number[] | null {
  const target = latest?.target_mm;
  if (!target || !target.length || !Array.from(target).every(Number.isFinite)) return null;
  return Array.from(target, (v) => Math.round(v * 1e4) / 1e4);
}

function showUndo(): void {
  const button = $<HTMLButtonElement>("shape-undo");
  button.disabled = !undoShapes.length;
  button.textContent = undoShapes.length ? `Undo last shape (${undoShapes.length})` : "Undo last shape";
}

$("shape-flat").addEventListener("click", () => {
  if (!device) return;
  void showShape(() => putShape(new Array(device!.rows * device!.cols).fill(0)),
                 "Could not show the flat surface", "the flat surface");
});

$("shape-undo").addEventListener("click", () => {
  const shape = undoShapes.pop();
  showUndo();
  if (!shape) return;
  void showShape(() => putShape(shape),
                 "Could not show the shape before", "the shape before", "", false).then((ok) => {
    if (!ok) {
      undoShapes.push(shape);
      showUndo();
    }
  });
});

$("message-close").addEventListener("click", clearMessage);

async function run(action: () => Promise<unknown>, what?: string): Promise<boolean> {
  try {
    await action();
    return true;
  } catch (e) {
    const message = String((e as Error).message ?? e);
    showMessage(what ? `${what}: ${message}` : message);
    return false;
  }
}

// --- selection and the finger ------------------------------------------------------------

function pinXY(index: number): [number, number] {
  const cols = device!.cols;
  return [index % cols, Math.floor(index / cols)];
}

function select(index: number): void {
  const changed = index !== selected;
  selected = index;
  if (scene) {
    scene.selected = index;
    scene.placeOutline();
  }
  const [x, y] = pinXY(index);
  $("selected-pin").textContent = `(${x}, ${y})`;
  $("set-pin-label").textContent = `(${x}, ${y})`;
  const target = latest?.target_mm[index];
  if (target !== undefined && Number.isFinite(target)) $<HTMLInputElement>("pin-height").value = target.toFixed(1);
  topCells.forEach((cell, i) => cell.classList.toggle("selected", i === index));
  if (topView && !topCells.length && shownFrame()) updateTopView(shownFrame()!);
  if (changed) {
    plots?.clear();
    fdPlot?.clear();
  }
  $("press-toggle").textContent = latest?.finger ? "Lift the finger" : `Press pin (${x}, ${y})`;
  if (replay) showReplayFrame();
  link.send({ type: "subscribe", rate_hz: 30, x, y, observer: $<HTMLSelectElement>("observer").value || "ekf" });
}

function sendPress(rampS = 0): void {
  if (!press) return;
  const [x, y] = pinXY(press.index);
  link.send(press.kind === "force" ? { type: "press", x, y, force_n: press.forceN, ...(rampS > 0 ? { ramp_s: rampS } : {}) }
    : { type: "press", x, y, depth_mm: press.depthMm });
  press.sentAt = performance.now();
  press.pending = false;
}

/** The finger's force on the slider, N. */
function sliderForce(): number {
  return Number($<HTMLInputElement>("press-force").value);
}

/** Whether a press should push with a force: in every haptic mode but rigid (which holds the shape). */
function pressesByForce(): boolean {
  return (latest?.haptic.mode ?? "rigid") !== "rigid";
}

function startForcePress(index: number): void {
  let ramp = 0;
  try {
    ramp = numberOf("press-ramp");
  } catch (e) {
    showMessage(String((e as Error).message ?? e));
    return;
  }
  press = { index, kind: "force", depthMm: 0, forceN: sliderForce(), sentAt: 0, pending: true };
  sendPress(ramp);
}

function lift(): void {
  press = null;
  link.send({ type: "release" });
}

// --- the link ------------------------------------------------------------------------------

let retryTimer: number | null = null;

function showLink(status: LinkStatus): void {
  const offline = !status.connected;
  document.body.classList.toggle("offline", offline);
  $<HTMLFieldSetElement>("controls").disabled = offline;
  $<HTMLFieldSetElement>("finger-panel").disabled = offline || !device?.simulated;
  deviceLink.setOffline(offline);
  $("overlay").hidden = !offline;
  const overlay = $("overlay");
  overlay.dataset.retryMs = String(status.retryInMs);
  overlay.dataset.attempt = String(status.attempt);
  if (retryTimer !== null) clearInterval(retryTimer);
  retryTimer = null;
  if (status.connected) {
    $("link").textContent = "connected";
    $("link").className = "up";
    return;
  }
  if (press) press = null;
  const due = performance.now() + status.retryInMs;
  const tick = () => {
    const left = Math.max(0, Math.ceil((due - performance.now()) / 1000));
    $("link").textContent = `disconnected · retrying in ${left} s`;
    $("link").className = "down";
    $("overlay-text").textContent = `The view and the numbers are not live; the controls are off. ` +
      `Reconnecting in ${left} s (attempt ${status.attempt}; the wait doubles each time, up to 16 s).`;
  };
  tick();
  retryTimer = window.setInterval(tick, 250);
}

const link = new Link({
  hello(hello) {
    if (session !== null && hello.session !== session) {
      // Another run of the server: its device time starts again, and the plots with it.
      plots?.clear();
      fdPlot?.clear();
    }
    session = hello.session;
    device = hello.device;
    $("device-name").textContent = `${hello.device.name} · ${hello.device.cols}×${hello.device.rows}` +
      (hello.device.simulated ? " (simulated)" : " (serial link)");
    deviceLink.setUp(hello.device);
    fillChoices("mode", hello.modes);
    modeChoices = hello.modes;
    haptic.setUp(hello);
    const slider = $<HTMLInputElement>("press-force");
    slider.max = String(Math.min(SLIDER_MAX_N, hello.limits?.max_press_force_n ?? SLIDER_MAX_N));
    $<HTMLFieldSetElement>("finger-panel").disabled = !hello.device.simulated;
    if (!hello.device.simulated) $("press-state").textContent = "no simulated finger on hardware";
    fillChoices("observer", hello.observers.map((name) => ({ name, description: `${name.toUpperCase()} force observer` })));
    setUpShapes(hello);
    setUpSupply(hello);
    if (!scene) {
      scene = new PinScene($("view"), hello.device, {
        select(index) {
          select(index);
        },
        start(index) {
          if (replay) {
            showMessage("A recording is being replayed: choose Back to live to press pins.");
            return;
          }
          if (!device!.simulated) {
            showMessage("Pressing needs the simulated finger, and there is none on hardware; a click selects a pin.");
            return;
          }
          if (index !== selected) select(index);
          if (pressesByForce()) {
            startForcePress(index);
            return;
          }
          press = { index, kind: "depth", depthMm: 0, forceN: 0, sentAt: 0, pending: true };
          sendPress();
        },
        move(depthPx) {
          if (!press || press.kind !== "depth") return;
          press.depthMm = Math.min(depthPx * DEPTH_MM_PER_PX, MAX_DEPTH_MM);
          press.pending = true;
          if (performance.now() - press.sentAt > 1000 / PRESS_RATE_HZ) sendPress();
        },
        end() {
          if (!press) return;
          lift();
        },
      });
      $("view").insertBefore(scene.renderer.domElement, $("topview"));
      plots = new PinPlots($("plots"));
      fdPlot = new ForceDepthPlot($("fd-plot"));
      buildTopView(hello.device.rows, hello.device.cols);
      teleop = new TeleopPanel({ selected: () => pinXY(selected), message: (text) => showMessage(text) });
      void teleop.start(hello.device.rows, hello.device.cols).catch(() => undefined);
      exposeForTests();
    }
    plots?.setVelocityEstimator(hello.device.velocity_estimator);
    select(selected);
  },
  telemetry(t) {
    latest = t;
    if (press?.pending && performance.now() - press.sentAt > 1000 / PRESS_RATE_HZ) sendPress();
    // The plots follow the selected pin: frames still about the last one (the subscription
    // changes a round trip later) would join two pins' histories.
    if (t.pin.x + device!.cols * t.pin.y === selected) {
      plots?.push(t);
      fdPlot?.push(t);
    }
    showWhenDrawn(t);
  },
  error(e) {
    showMessage(e.message);
  },
  status: showLink,
});

/** The newest telemetry frame not yet shown, and whether an animation frame is asked for it. */
let unshown: Telemetry | null = null;
let showAsked = false;
/** The live frame last drawn: what the tests' `latest()` reads, so that a state they wait for is
 * already on the page when the wait ends. */
let drawn: Telemetry | null = null;

/** Show telemetry once per animation frame, the newest frame only: frames that come faster
 * than the page draws them (10,000 pins on a slow machine) are recorded by the plots but not
 * each drawn, so that a click (STOP ALL, the end of a drag) never waits behind a queue of
 * frames to draw. */
function showWhenDrawn(t: Telemetry): void {
  unshown = t;
  if (showAsked) return;
  showAsked = true;
  requestAnimationFrame(() => {
    showAsked = false;
    const frame = unshown;
    unshown = null;
    if (!frame) return;
    drawn = frame;
    if (!replay) scene?.update(frame);
    plots?.draw();
    fdPlot?.show();
    haptic.update(frame);
    deviceLink.update(frame);
    showFinger(frame);
    showTelemetry(frame);
    showTelemetryRate();
    placeAlerts();
  });
}

$("reconnect-now").addEventListener("click", () => link.retryNow());

function fillChoices(id: string, choices: { name: string; description: string }[]): void {
  const el = $<HTMLSelectElement>(id);
  const current = el.value;
  el.replaceChildren(...choices.map((c) => new Option(c.name, c.name)));
  if (current && choices.some((c) => c.name === current)) el.value = current;
  el.title = choices.map((c) => `${c.name}: ${c.description}`).join("\n");
}

// --- telemetry -----------------------------------------------------------------------------

function fmt(v: number | null | undefined, digits = 2): string {
  return v === null || v === undefined || !Number.isFinite(v) ? "–" : v.toFixed(digits);
}

/** Height from an end stop within which the EKF sees no force, mm (two sensor counts). */
const END_STOP_BAND_MM = 0.5;

/** Why an observer's estimate of a pin at `heightMm` is flagged not valid, in words. */
function whyNotValid(observer: string, heightMm: number): string {
  if (observer !== "ekf") {
    return `not valid: the ${observer.toUpperCase()} observer sees force only while the pin moves with its valve open ` +
      "and not saturated; here the pin is at rest, its valve closed or saturated, or its column sealed.";
  }
  const onStop = heightMm <= END_STOP_BAND_MM || heightMm >= device!.stroke_mm - END_STOP_BAND_MM;
  return onStop
    ? "not valid: the pin rests on an end stop, which takes whatever pushes it, so no force shows in its motion."
    : "not valid: the estimate could not be computed from this reading.";
}

function showTelemetry(t: Telemetry): void {
  showHealth(t);
  if (replay) return; // the view and the readout show the replay
  const p = t.pin;
  const i = p.x + device!.cols * p.y;
  const touching = t.contact[i] === 1;
  const lines = [
    `pin (${p.x}, ${p.y})   height ${fmt(p.height_mm)} mm   target ${fmt(p.target_mm)} mm`,
    `force estimate (${t.observer.toUpperCase()}) ${fmt(p.force_n)} N${p.force_valid ? "" : " (not valid)"}` +
      (p.true_force_n !== null ? `   true ${fmt(p.true_force_n)} N` : ""),
    (touching ? "CONTACT" : "no contact") +
      (t.hot_area[i] ? "   hot area" : t.touch_sensed?.[i] ? "   light touch sensed (pin kept sealed)" : ""),
  ];
  const drifted = t.drifted_pins?.find((d) => d.x === p.x && d.y === p.y);
  if (drifted) lines.push(`off its calibration: ${drifted.message}`);
  if (p.haptic_target_mm !== null) {
    lines.push(`haptic (${t.haptic.mode}): renders ${fmt(p.haptic_target_mm)} mm, takes ${fmt(p.haptic_force_n)} N`);
  }
  if (t.finger) {
    const how = t.finger.force_n !== null ? `pushing ${t.finger.force_n.toFixed(2)} N` : `pressing ${fmt(t.finger.depth_mm, 1)} mm`;
    const n = t.finger.pins.length;
    lines.push(`finger ${how} on ${n} pin${n === 1 ? "" : "s"}`);
  }
  const readout = $("readout");
  const text = document.createElement("div");
  text.textContent = lines.join("\n");
  const parts: Node[] = [text];
  if (!p.force_valid) {
    const why = document.createElement("div");
    why.className = "why";
    why.textContent = whyNotValid(t.observer, p.height_mm);
    parts.push(why);
  }
  readout.replaceChildren(...parts);
  readout.classList.toggle("contact", touching);
  readout.dataset.forceN = String(p.true_force_n ?? p.force_n);
  readout.dataset.contact = String(touching);
  if (topView) updateTopView(t);
}

/** Telemetry frames counted at the start of the present one-second window, and the rate of the last. */
const telemetryWindow = { at: 0, frames: 0, rate: 0 };

/** The telemetry row of the health panel: frames per second received and the last frame's size. */
function showTelemetryRate(): void {
  const now = performance.now();
  const stats = link.stats;
  if (now - telemetryWindow.at >= 1000) {
    if (telemetryWindow.at > 0) telemetryWindow.rate = ((stats.frames - telemetryWindow.frames) * 1000) / (now - telemetryWindow.at);
    telemetryWindow.at = now;
    telemetryWindow.frames = stats.frames;
  }
  const kb = stats.lastBytes / 1024;
  $("h-telemetry").textContent = `${telemetryWindow.rate.toFixed(0)} /s · ${kb < 10 ? kb.toFixed(1) : kb.toFixed(0)} kB`;
}

/** Seconds as the page says a wait: "12 s", "2 min 5 s". */
function duration(s: number): string {
  const whole = Math.max(1, Math.round(s));
  if (whole < 60) return `${whole} s`;
  return `${Math.floor(whole / 60)} min ${whole % 60} s`;
}

/** The refresh's state under the schedule (a progress bar and what it does, with the time
 * left) and in the loop-health panel. */
function showRefresh(r: RefreshProgress): void {
  const box = $("refresh-status");
  box.dataset.state = r.state;
  const bar = $<HTMLProgressElement>("refresh-bar");
  bar.hidden = r.state !== "refreshing";
  bar.value = r.pins ? r.on_target / r.pins : 0;
  const pins = `${r.on_target.toLocaleString("en")} of ${r.pins.toLocaleString("en")} pins on target`;
  $("h-busy").textContent = r.state === "idle" ? "idle" : `${r.state} · ${pins}`;
  const text = r.state === "queued" ? "refresh: queued, starting"
    : r.state === "planning" ? "refresh: planning the refresh (the optimising planner's search)…"
    : r.state === "refreshing"
      ? `refreshing · ${pins} · ${duration(r.elapsed_s)} so far` +
        (r.eta_s !== null ? ` · about ${duration(r.eta_s)} left at this pace` : "")
      : `refresh: idle · ${pins}`;
  $("refresh-text").textContent = text;
}

/** A recording's tick rate as the page says it: "every tick (1000 Hz)" or "3.8 Hz". */
function recordRate(hz: number, tickHz: number): string {
  return Math.abs(hz / tickHz - 1) < 1e-6 ? `every tick (${hz.toFixed(0)} Hz)` : `${hz < 10 ? hz.toFixed(1) : hz.toFixed(0)} Hz`;
}

/** Bytes as MB (10^6), one decimal under 10. */
function megabytes(bytes: number): string {
  const mb = bytes / 1e6;
  return `${mb < 10 ? mb.toFixed(1) : mb.toFixed(0)} MB`;
}

/** The panels that always follow the live device: loop health, mode, recording. */
function showHealth(t: Telemetry): void {
  const loop = t.loop;
  $("h-time").textContent = `${t.time_s.toFixed(2)} s`;
  $("h-rate").textContent = `${loop.rate_hz.toFixed(0)} / ${loop.nominal_rate_hz.toFixed(0)} Hz`;
  $("h-overruns").textContent = `${loop.overruns} / ${loop.skipped}`;
  $("h-faults").textContent = String(loop.faults);
  showSupply(t);
  showDisabled(t);
  showDrifted(t);
  showRefresh(t.refresh);
  $("loop-health").classList.toggle("behind", loop.behind);
  const warning = $("loop-warning");
  warning.hidden = !loop.behind;
  if (loop.behind) {
    warning.textContent = `The loop is falling behind: ${loop.rate_hz.toFixed(0)} of ${loop.nominal_rate_hz.toFixed(0)} Hz, ` +
      `${loop.skipped_recent} skipped periods and ${loop.overruns_recent} late ticks in the last ${loop.window_s.toFixed(0)} s. ` +
      "Control and the plots are less accurate; close other programs or lower the load.";
  }

  const modeEl = $<HTMLSelectElement>("mode");
  if (document.activeElement !== modeEl) modeEl.value = t.mode;
  $("mode-help").textContent = `${modeChoices.find((c) => c.name === t.mode)?.description ?? ""}.`;
  const showing = t.mode === "display";
  $("mode-off-hint").hidden = showing;
  for (const el of document.querySelectorAll<HTMLButtonElement | HTMLInputElement>(".shows")) {
    el.disabled = !showing;
    el.title = showing ? "" : "The mode is off: choose the mode display to show shapes";
  }

  const r = t.recording;
  $<HTMLButtonElement>("record-start").disabled = r.active;
  $<HTMLButtonElement>("record-stop").disabled = !r.active;
  const state = r.active ? `recording ${r.seconds.toFixed(1)} s of at most ${r.limit_s} s`
    : r.available ? `last recording ${r.seconds.toFixed(1)} s` : "not recording";
  $("record-status").textContent = `${state} · records ${recordRate(r.rate_hz, t.loop.nominal_rate_hz)}, ${megabytes(r.bytes_per_s)}/s`;
  $("record-download").hidden = !r.available || r.active;
  $<HTMLButtonElement>("replay-last").disabled = !r.available || r.active;
}

// --- the supply line -----------------------------------------------------------------------

let supplySpec: Hello["supply"] | null = null;

function setUpSupply(hello: Hello): void {
  supplySpec = hello.supply;
  fillChoices("supply-controller", hello.supply.controllers);
  const input = $<HTMLInputElement>("supply-psi");
  input.min = String(hello.supply.min_psi);
  input.max = String(hello.supply.max_psi);
  $("supply-range").textContent = `${hello.supply.min_psi.toFixed(2)}–${hello.supply.max_psi.toFixed(2)}`;
  input.title = `Supply-line pressure to hold, psi gauge: ${hello.supply.min_psi.toFixed(2)} (holds the pins) to ` +
    `${hello.supply.max_psi.toFixed(2)} (the regulator's)`;
}

function showSupply(t: Telemetry): void {
  const target = t.supply_target_psi;
  $("h-supply").textContent = `${t.supply_psi.toFixed(1)} psi` + (target !== null ? ` → ${target.toFixed(1)}` : "") +
    (t.supply_lost ? " · PUMP LOST" : "");
  $("loop-health").classList.toggle("pump-lost", t.supply_lost);
  const status = $("supply-status");
  status.textContent = target !== null
    ? `regulating at ${target.toFixed(2)} psi (${t.supply_controller ?? "?"}); line ${t.supply_psi.toFixed(2)} psi`
    : `not regulating: the line is on its regulator (${t.supply_psi.toFixed(2)} psi)`;
  status.classList.toggle("regulating", target !== null);
  const apply = $<HTMLButtonElement>("supply-apply");
  apply.disabled = t.mode !== "display";
  apply.title = apply.disabled ? "The mode is off (the safe state keeps the line on its regulator): choose the mode display first"
    : "Regulate the supply line at the setpoint with the controller chosen";
  $<HTMLButtonElement>("supply-release").disabled = target === null;
  const warning = $("pump-warning");
  warning.hidden = !t.supply_lost;
  document.body.classList.toggle("pump-lost", t.supply_lost);
  if (t.supply_lost) {
    const hold = supplySpec ? `${supplySpec.min_psi.toFixed(1)} psi` : "the holding pressure";
    warning.replaceChildren(Object.assign(document.createElement("b"), { textContent: "PUMP LOST" }),
      text(` · The supply line is fed but stays at ${t.supply_psi.toFixed(1)} psi, below ${hold} (what holds the pins up): ` +
           "pins cannot rise or hold a shape. Check the pump and the supply line."));
  }
}

/** List the pins out of service (a failed check) above the view; the view draws them dark. */
function showDisabled(t: Telemetry): void {
  const pins = t.disabled_pins ?? [];
  const warning = $("disabled-warning");
  const key = pins.map((p) => `${p.x},${p.y}:${p.reason}`).join("|");
  if (warning.dataset.key === key) return;
  warning.dataset.key = key;
  warning.hidden = pins.length === 0;
  if (!pins.length) {
    placeAlerts();
    return;
  }
  // One line per reason (a dead row valve takes a whole row out, for one cause).
  const byReason = new Map<string, string[]>();
  for (const p of pins) byReason.set(p.reason, [...(byReason.get(p.reason) ?? []), `(${p.x}, ${p.y})`]);
  const list = document.createElement("ul");
  list.replaceChildren(...[...byReason].map(([reason, at]) => Object.assign(document.createElement("li"), {
    textContent: `${at.length > 1 ? "pins" : "pin"} ${at.join(", ")}: ${reason}`,
  })));
  warning.replaceChildren(
    Object.assign(document.createElement("b"), { textContent: `${pins.length} PIN${pins.length > 1 ? "S" : ""} OUT OF SERVICE` }),
    text(" · drawn dark; displays leave them where they are and touches on them are ignored."),
    list,
  );
  placeAlerts();
}

/** List the pins whose model drifted from its calibration in use, with a way to recalibrate
 *  them from what was measured (the device keeps running). */
function showDrifted(t: Telemetry): void {
  const pins = t.drifted_pins ?? [];
  const notice = $("drift-warning");
  const key = pins.map((p) => `${p.x},${p.y}:${p.message}`).join("|");
  if (notice.dataset.key === key) return;
  notice.dataset.key = key;
  notice.hidden = pins.length === 0;
  if (pins.length) {
    const list = document.createElement("ul");
    list.replaceChildren(...pins.map((p) => Object.assign(document.createElement("li"), {
      textContent: `pin (${p.x}, ${p.y}): ${p.message}`,
    })));
    const button = Object.assign(document.createElement("button"), {
      id: "drift-recalibrate", textContent: "Recalibrate from use",
      title: "Give these pins the values measured in use; the shape stays on display",
    });
    button.addEventListener("click", async () => {
      const done = await run(() => call("POST", "/api/pins/recalibrate", {}), "Could not recalibrate the pins");
      if (done) showMessage("Recalibrated from what was measured in use; the pins are followed again from their new values.", true);
    });
    notice.replaceChildren(
      Object.assign(document.createElement("b"), { textContent: `${pins.length} PIN${pins.length > 1 ? "S OFF THEIR" : " OFF ITS"} CALIBRATION` }),
      text(" · measured in use: "), button, list,
    );
  }
  placeAlerts();
}

/** Keep the readout and the view's tools below the warnings across the top of the view. */
function placeAlerts(): void {
  const height = $("alerts").offsetHeight;
  $("view").style.setProperty("--alerts-h", height ? `${height + 6}px` : "0px");
}

async function applySupply(): Promise<void> {
  const controller = $<HTMLSelectElement>("supply-controller").value || "default";
  if (await run(() => call("PUT", "/api/supply", { psi: numberOf("supply-psi"), controller }), "Could not set the supply pressure")) {
    clearMessage();
  }
}

$("supply-apply").addEventListener("click", applySupply);
$("supply-psi").addEventListener("keydown", (e) => {
  if (e.key === "Enter" && !$<HTMLButtonElement>("supply-apply").disabled) applySupply();
});
$("supply-release").addEventListener("click", async () => {
  if (await run(() => call("DELETE", "/api/supply"), "Could not release the supply line")) clearMessage();
});

// --- the top view ------------------------------------------------------------------------

// Small arrays show each pin as a cell with its height and target in mm; larger ones as one
// canvas, a square of the pin's colour each (numbers drawn where a square is large enough, and
// the pin under the pointer named below it), so that a 100×100 array adds no 10,000 elements.
// Both select a pin by a click and paint by a drag.

/** The pin under a pointer on the top view's canvas, or null. */
function canvasPin(e: PointerEvent): number | null {
  const canvas = $<HTMLCanvasElement>("topcanvas");
  const rect = canvas.getBoundingClientRect();
  const { rows, cols } = device!;
  const x = Math.floor(((e.clientX - rect.left) / rect.width) * cols);
  const y = rows - 1 - Math.floor(((e.clientY - rect.top) / rect.height) * rows); // front row at the bottom
  return x >= 0 && x < cols && y >= 0 && y < rows ? x + cols * y : null;
}

function topPointerDown(i: number, e: PointerEvent): void {
  if (!$<HTMLInputElement>("paint").checked) return;
  e.preventDefault();
  try {
    brush = numberOf("brush-height");
  } catch (error) {
    showMessage(`Could not paint: ${(error as Error).message}`);
    return;
  }
  painted = new Map();
  paint(i);
}

function topPointerEnter(i: number): void {
  if (painted && !painted.has(i)) paint(i);
}

function topClick(i: number): void {
  if (!$<HTMLInputElement>("paint").checked) select(i);
}

function buildTopView(rows: number, cols: number): void {
  const grid = $("topgrid");
  if (rows * cols > TOP_CELLS_MAX_PINS) {
    grid.hidden = true;
    const canvas = document.createElement("canvas");
    canvas.id = "topcanvas";
    grid.after(canvas);
    $("topview-axis").textContent = "seen from above · coloured as in the 3D view · x → · front row (y = 0) at the bottom · " +
      "point at a pin for its height in mm";
    canvas.addEventListener("pointerdown", (e) => {
      const i = canvasPin(e);
      if (i !== null) topPointerDown(i, e);
    });
    canvas.addEventListener("pointermove", (e) => {
      const i = canvasPin(e);
      hovered = i;
      if (i !== null) topPointerEnter(i);
      showHovered();
    });
    canvas.addEventListener("pointerleave", () => {
      hovered = null;
      showHovered();
    });
    canvas.addEventListener("click", (e) => {
      const i = canvasPin(e as PointerEvent);
      if (i !== null) topClick(i);
    });
    return;
  }
  grid.style.gridTemplateColumns = `repeat(${cols}, auto)`;
  topCells = Array.from({ length: rows * cols }, (_, i) => {
    const cell = document.createElement("div");
    cell.className = "cell";
    cell.dataset.index = String(i);
    const [x, y] = [i % cols, Math.floor(i / cols)];
    cell.title = `pin (${x}, ${y})`;
    cell.innerHTML = '<span class="h">–</span><span class="t"></span>';
    cell.addEventListener("pointerdown", (e) => topPointerDown(i, e));
    cell.addEventListener("pointerenter", () => topPointerEnter(i));
    cell.addEventListener("click", () => topClick(i));
    return cell;
  });
  // Seen from above with the front row (y = 0) at the bottom: rows from the last to the first.
  for (let y = rows - 1; y >= 0; y--) for (let x = 0; x < cols; x++) grid.appendChild(topCells[x + cols * y]);
}

/** Pins painted by the brush in the drag under way, and their heights, mm. */
let painted: Map<number, number> | null = null;
/** The brush height of the drag under way, mm (read from its field when the drag starts). */
let brush = 0;
/** The pin under the pointer on the top view's canvas. */
let hovered: number | null = null;

function paint(i: number): void {
  const height = brush;
  painted!.set(i, height);
  if (topCells.length) {
    topCells[i].classList.add("painted");
    (topCells[i].lastChild as HTMLElement).textContent = `→ ${height.toFixed(1)}`;
  } else {
    const frame = shownFrame();
    if (frame) updateTopView(frame);
  }
}

/** Display the shape with the painted pins changed (the others keep their target, or their height where none). */
async function finishPainting(): Promise<void> {
  const strokes = painted;
  painted = null;
  for (const cell of topCells) cell.classList.remove("painted");
  if (!strokes || !latest) return;
  const now = latest;
  const heights = Array.from(now.target_mm, (t, i) => strokes.get(i) ?? (Number.isFinite(t) ? t : Math.max(now.heights_mm[i], 0)));
  await showShape(() => putShape(heights),
                  "Could not display the painted shape", "the painted shape");
}

document.addEventListener("pointerup", () => {
  if (painted) finishPainting();
});

/** A painted pin's colour on the canvas: the height colours at the brush height. */
const BRUSH_LOW = new Color(PALETTE.low);
const BRUSH_HIGH = new Color(PALETTE.high);

/** The top view canvas's one-pixel-a-pin image, scaled up without smoothing. */
let topPixels: { canvas: HTMLCanvasElement; image: ImageData } | null = null;

function updateTopView(t: PinArrays): void {
  const by = $<HTMLSelectElement>("colour-by").value as ColourBy;
  if (!topCells.length) {
    drawTopCanvas(t, by);
    showHovered();
    return;
  }
  topCells.forEach((cell, i) => {
    const colour = pinColour(t, i, by, device!.stroke_mm);
    cell.style.background = `#${colour.getHexString()}`;
    cell.style.color = colour.r * 0.3 + colour.g * 0.59 + colour.b * 0.11 > 0.45 ? "#000" : "#fff";
    (cell.firstChild as HTMLElement).textContent = fmt(t.heights_mm[i], 1);
    const target = painted?.get(i) ?? t.target_mm[i];
    (cell.lastChild as HTMLElement).textContent = Number.isFinite(target) ? `→ ${target.toFixed(1)}` : "";
    cell.classList.toggle("selected", i === selected);
  });
}

/** Draw the pins on the top view's canvas: a square each, as large as the view allows. */
function drawTopCanvas(t: PinArrays, by: ColourBy): void {
  const { rows, cols, stroke_mm: stroke } = device!;
  const canvas = $<HTMLCanvasElement>("topcanvas");
  const view = $("view");
  // Below the readout and the alerts (the top view's padding keeps them clear), with room for the axis line.
  const below = view.clientHeight - parseFloat(getComputedStyle($("topview")).paddingTop || "0");
  const cell = Math.max(1, Math.floor(Math.min((view.clientWidth * 0.9) / cols, (below - 60) / rows)));
  if (canvas.width !== cell * cols || canvas.height !== cell * rows) {
    canvas.width = cell * cols;
    canvas.height = cell * rows;
  }
  if (!topPixels) {
    const small = document.createElement("canvas");
    small.width = cols;
    small.height = rows;
    topPixels = { canvas: small, image: new ImageData(cols, rows) };
  }
  const data = topPixels.image.data;
  const colour = new Color();
  for (let i = 0; i < rows * cols; i++) {
    const x = i % cols, y = Math.floor(i / cols);
    const k = 4 * (x + cols * (rows - 1 - y)); // front row at the bottom
    const paintedHere = painted?.get(i);
    const c = paintedHere !== undefined ? colour.lerpColors(BRUSH_LOW, BRUSH_HIGH, Math.min(Math.max(paintedHere / stroke, 0), 1))
      : pinColour(t, i, by, stroke, colour);
    const hex = c.getHex(); // sRGB, as the cells and the legend show it (c.r, g, b are linear)
    data[k] = (hex >> 16) & 255;
    data[k + 1] = (hex >> 8) & 255;
    data[k + 2] = hex & 255;
    data[k + 3] = 255;
  }
  topPixels.canvas.getContext("2d")!.putImageData(topPixels.image, 0, 0);
  const ctx = canvas.getContext("2d")!;
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(topPixels.canvas, 0, 0, canvas.width, canvas.height);
  // The selected pin: a white frame, at least a few pixels across.
  const [sx, sy] = pinXY(selected);
  const pad = Math.max(2, cell * 0.15);
  ctx.strokeStyle = PALETTE.outline;
  ctx.lineWidth = Math.max(1.5, cell * 0.12);
  ctx.strokeRect(sx * cell - pad, (rows - 1 - sy) * cell - pad, cell + 2 * pad, cell + 2 * pad);
}

/** Name the pin under the pointer on the top view's canvas, with its height and target in mm. */
function showHovered(): void {
  const el = $("topview-hover");
  const frame = shownFrame();
  if (hovered === null || !frame) {
    el.textContent = "\u00a0";
    return;
  }
  const [x, y] = pinXY(hovered);
  const target = painted?.get(hovered) ?? frame.target_mm[hovered];
  el.textContent = `pin (${x}, ${y}): ${fmt(frame.heights_mm[hovered], 1)} mm` +
    (Number.isFinite(target) ? ` → ${target.toFixed(1)} mm` : "") + (frame.contact[hovered] ? " · contact" : "");
}

/** Whether the 3D view shows each pin's number (the top view has its own). */
let pinNumbersOn = false;

function setTopView(on: boolean): void {
  topView = on;
  $("topview").hidden = !on;
  scene?.showPinNumbers(pinNumbersOn && !on);
  $("toggle-view").textContent = on ? "3D view" : "Top view (mm)";
  const frame = shownFrame();
  if (on && frame) updateTopView(frame);
}

/** The frame the view shows: the replay's, or the latest live one. */
function shownFrame(): Telemetry | null {
  if (!replay || !latest) return latest;
  return { ...latest, ...replay.frames[replay.index], time_s: replay.data.time_s[replay.index] };
}

// --- replay of a recording -----------------------------------------------------------------

function startReplay(data: Replay): void {
  if (press) {
    press = null;
    link.send({ type: "release" });
  }
  replay = { data, frames: replayFrames(data), t: 0, index: 0, playing: false, last: 0 };
  document.body.classList.add("replaying");
  $("timeline").hidden = false;
  $("plots-note").hidden = false;
  showReplayFrame();
}

function stopReplay(): void {
  replay = null;
  document.body.classList.remove("replaying");
  $("timeline").hidden = true;
  $("plots-note").hidden = true;
  if (latest) {
    scene?.update(latest);
    showTelemetry(latest);
  }
}

/** The last frame at or before time `t`, s. */
function frameAt(times: number[], t: number): number {
  let lo = 0, hi = times.length - 1;
  while (lo < hi) {
    const mid = (lo + hi + 1) >> 1;
    if (times[mid] <= t) lo = mid;
    else hi = mid - 1;
  }
  return lo;
}

function showReplayFrame(): void {
  if (!replay) return;
  const r = replay.data;
  replay.index = frameAt(r.time_s, replay.t);
  const frame = shownFrame()!;
  scene?.update(frame);
  if (topView) updateTopView(frame);
  $<HTMLInputElement>("replay-slider").value = String(Math.round((replay.t / Math.max(r.duration_s, 1e-9)) * 1000));
  $("replay-time").textContent = `${replay.t.toFixed(2)} / ${r.duration_s.toFixed(2)} s`;
  $("replay-play").textContent = replay.playing ? "❚❚ Pause" : "▶ Play";
  const i = selected, f = replay.frames[replay.index];
  const [x, y] = pinXY(i);
  const title = document.createElement("div");
  title.className = "replay";
  title.textContent = `REPLAY of ${r.name} at ${replay.t.toFixed(2)} s`;
  const body = document.createElement("div");
  body.textContent = [
    `pin (${x}, ${y})   height ${fmt(f.heights_mm[i])} mm   target ${fmt(f.target_mm[i])} mm`,
    `force ${fmt(f.force_n[i])} N   ${f.contact[i] ? "CONTACT" : "no contact"}${f.hot_area[i] ? "   hot area" : ""}`,
  ].join("\n");
  $("readout").replaceChildren(title, body);
}

function playStep(now: number): void {
  if (!replay || !replay.playing) return;
  const speed = Number($<HTMLSelectElement>("replay-speed").value);
  replay.t = Math.min(replay.t + ((now - replay.last) / 1000) * speed, replay.data.duration_s);
  replay.last = now;
  if (replay.t >= replay.data.duration_s) replay.playing = false;
  showReplayFrame();
  if (replay.playing) requestAnimationFrame(playStep);
}

function togglePlay(): void {
  if (!replay) return;
  if (!replay.playing && replay.t >= replay.data.duration_s) replay.t = 0; // from the start again
  replay.playing = !replay.playing;
  replay.last = performance.now();
  showReplayFrame();
  if (replay.playing) requestAnimationFrame(playStep);
}

$("replay-play").addEventListener("click", togglePlay);
$("replay-exit").addEventListener("click", stopReplay);
$("replay-slider").addEventListener("input", (e) => {
  if (!replay) return;
  replay.t = (Number((e.target as HTMLInputElement).value) / 1000) * replay.data.duration_s;
  showReplayFrame();
});
document.addEventListener("keydown", (e) => {
  if (e.key === " " && replay && !(e.target instanceof HTMLInputElement || e.target instanceof HTMLSelectElement)) {
    e.preventDefault();
    togglePlay();
  }
});
$("replay-last").addEventListener("click", () =>
  run(async () => startReplay(await call("GET", "/api/recording/replay")), "Could not replay the last recording"));
$<HTMLInputElement>("replay-file").addEventListener("change", async (e) => {
  const input = e.target as HTMLInputElement;
  const file = input.files?.[0];
  if (!file) return;
  const ok = await run(async () => startReplay(await call("POST", apiUrl("/api/replay", { name: file.name }), file,
                                                          "application/octet-stream")), `Could not replay ${file.name}`);
  input.value = "";
  if (ok) clearMessage();
});

$("toggle-view").addEventListener("click", () => setTopView(!topView));
$("paint").addEventListener("change", () => $("topgrid").classList.toggle("painting", $<HTMLInputElement>("paint").checked));
$("pin-numbers").addEventListener("click", () => {
  if (!scene) return;
  pinNumbersOn = !pinNumbersOn;
  const shown = scene.showPinNumbers(pinNumbersOn && !topView);
  $("pin-numbers").setAttribute("aria-pressed", String(pinNumbersOn));
  if (pinNumbersOn && !shown && !topView) {
    pinNumbersOn = false;
    $("pin-numbers").setAttribute("aria-pressed", "false");
    showMessage(`Pin numbers are drawn on arrays of up to ${PIN_NUMBERS_MAX} pins; the top view names the pin under the pointer.`);
  }
});
$("reset-view").addEventListener("click", () => {
  setTopView(false);
  scene?.resetView();
});

// --- shapes --------------------------------------------------------------------------------

function paramLabel(p: ParamSpec): string {
  const base = p.unit ? p.name.slice(0, -(p.unit.length + 1)) : p.name;
  return base.replace(/_/g, " ");
}

function setUpShapes(hello: Hello): void {
  primitives = hello.primitives ?? [];
  const el = $<HTMLSelectElement>("primitive");
  const current = el.value;
  el.replaceChildren(...primitives.map((p) => new Option(p.name.replace(/_/g, " "), p.name)));
  if (current && primitives.some((p) => p.name === current)) el.value = current;
  showParams();
  const stroke = hello.device.stroke_mm;
  for (const id of ["image-low", "image-high", "stl-low", "stl-high", "pin-height", "brush-height"]) $<HTMLInputElement>(id).max = String(stroke);
  $<HTMLInputElement>("image-high").value = String(stroke);
  $<HTMLInputElement>("stl-high").value = String(stroke);
  Object.assign($<HTMLInputElement>("stl-offset"), { min: String(-stroke), max: String(stroke) });
}

function showParams(): void {
  const spec = primitives.find((p) => p.name === $<HTMLSelectElement>("primitive").value);
  const box = $("primitive-params");
  box.replaceChildren();
  for (const p of spec?.params ?? []) {
    const id = `param-${p.name}`;
    const label = document.createElement("label");
    label.htmlFor = id;
    label.textContent = paramLabel(p);
    const input = document.createElement("input");
    Object.assign(input, { id, type: "number", value: String(p.default), min: String(p.min), max: String(p.max),
                           step: String(p.step ?? (p.unit === "mm" ? 0.5 : 0.1)) });
    input.dataset.param = p.name;
    const cell = document.createElement("span");
    cell.append(input, p.unit ? ` ${p.unit}` : "");
    box.append(label, cell);
  }
}

$("primitive").addEventListener("change", showParams);

function schedule(): string {
  return $<HTMLSelectElement>("schedule").value;
}

$("show-braille").addEventListener("click", async () => {
  const text = $<HTMLInputElement>("braille-text").value;
  await showShape(() => call("POST", "/api/shape/braille", { text, raised_mm: numberOf("braille-raised"), schedule: schedule() }),
                  `Could not display "${text}" in Braille`, `"${text}" in Braille`);
});

$("show-primitive").addEventListener("click", async () => {
  const name = $<HTMLSelectElement>("primitive").value;
  const spec = primitives.find((p) => p.name === name);
  const what = `the ${name.replace(/_/g, " ")}`;
  await showShape(() => {
    const params: Record<string, number> = {};
    for (const input of $("primitive-params").querySelectorAll<HTMLInputElement>("input")) {
      const p = spec?.params.find((q) => q.name === input.dataset.param);
      params[input.dataset.param!] = readNumber(input, p ? paramLabel(p) : input.dataset.param!, p?.unit ?? "");
    }
    return call("POST", "/api/shape/primitive", { name, params, schedule: schedule(), clip: clipping() });
  }, `Could not display ${what}`, what);
});

// --- animation: a travelling wave, looped on the server ------------------------------------

/** Largest number of heights an animation request carries (keeps the body well under the
 * server's 1 MB JSON limit on large arrays). */
const ANIMATION_MAX_VALUES = 60_000;

/** One cycle of a wave travelling along x (a wavelength of 4 pins) about mid-stroke, in
 * `frames` frames: looped, it moves without a jump. */
function travellingWave(rows: number, cols: number, frames: number, amplitudeMm: number): number[][] {
  const out: number[][] = [];
  for (let k = 0; k < frames; k++) {
    const frame: number[] = [];
    for (let y = 0; y < rows; y++)
      for (let x = 0; x < cols; x++) frame.push(Math.round((24 + amplitudeMm * Math.sin(2 * Math.PI * (x / 4 - k / frames))) * 1000) / 1000);
    out.push(frame);
  }
  return out;
}

let animationPoll: number | null = null;

async function showAnimationState(): Promise<void> {
  try {
    const s = (await call("GET", "/api/animation")) as { playing: boolean; frame?: number; frames?: number; shown?: number; complete?: number };
    $("anim-state").textContent = s.playing
      ? `frame ${(s.frame ?? 0) + 1}/${s.frames}, ${s.shown} shown, ${s.complete} complete`
      : "stopped";
    if (!s.playing && animationPoll !== null) {
      clearInterval(animationPoll);
      animationPoll = null;
    }
  } catch {
    $("anim-state").textContent = "";
  }
}

$("anim-source").addEventListener("change", () => {
  const images = $<HTMLSelectElement>("anim-source").value === "images";
  for (const el of document.querySelectorAll<HTMLElement>(".anim-wave")) el.hidden = images;
  for (const el of document.querySelectorAll<HTMLElement>(".anim-images")) el.hidden = !images;
});

/** The chosen images as frames (mm, flat row-major), in file-name order (numbers counted as
 * numbers: frame2 before frame10), each mapped by the server as the Image section says. */
async function imageFrames(pins: number): Promise<number[][]> {
  const files = Array.from($<HTMLInputElement>("anim-images").files ?? [])
    .sort((a, b) => a.name.localeCompare(b.name, undefined, { numeric: true }));
  if (files.length < 2) throw new Error(`choose two or more images (${files.length} chosen)`);
  const most = Math.floor(ANIMATION_MAX_VALUES / pins);
  if (files.length > most) throw new Error(`${files.length} images chosen; at most ${most} frames are taken on this array`);
  const frames: number[][] = [];
  for (const file of files) {
    const query = { ...uploadQuery("image", file), show: "false" };
    const answer = await call("POST", apiUrl("/api/shape/image", query), file, file.type || "application/octet-stream");
    frames.push(answer.result.heights_mm);
  }
  return frames;
}

$("anim-play").addEventListener("click", async () => {
  if (!device) return;
  let fps = 0, amplitude = 0;
  if (!(await run(async () => {
    fps = numberOf("anim-fps");
    if ($<HTMLSelectElement>("anim-source").value !== "images") amplitude = numberOf("anim-amplitude");
  }, "Could not play the animation"))) return;
  const pins = device.rows * device.cols;
  // About three seconds a cycle, fewer frames where the array is large.
  const frames = Math.max(2, Math.min(Math.round(3 * fps), Math.floor(ANIMATION_MAX_VALUES / pins)));
  const source = $<HTMLSelectElement>("anim-source").value;
  let framesMm: number[][];
  if (source === "images") {
    let read: number[][] | null = null;
    if (!(await run(async () => { read = await imageFrames(pins); }, "Could not read the animation's images"))) return;
    framesMm = read!;
  } else {
    framesMm = travellingWave(device.rows, device.cols, frames, amplitude);
  }
  const body = { frames_mm: framesMm, fps, loop: true, schedule: schedule() };
  if (await run(() => call("POST", "/api/animation", body), "Could not play the animation")) {
    clearMessage();
    if (animationPoll === null) animationPoll = window.setInterval(showAnimationState, 1000);
    await showAnimationState();
  }
});

$("anim-stop").addEventListener("click", async () => {
  if (await run(() => call("DELETE", "/api/animation"), "Could not stop the animation")) await showAnimationState();
});

$("set-pin").addEventListener("click", async () => {
  const [x, y] = pinXY(selected);
  await showShape(() => call("PUT", "/api/shape/pin", { x, y, height_mm: numberOf("pin-height"), schedule: schedule() }),
                  `Could not set pin (${x}, ${y})`, `pin (${x}, ${y})`);
});

/** How an uploaded mesh's heights are read: "auto" (a surface saved here at its own heights,
 * any other mesh fitted), "fit" (fitted to lowest…top) or "scale" (scale × height + offset). */
function stlHeights(): "auto" | "fit" | "scale" {
  return $<HTMLSelectElement>("stl-heights").value as "auto" | "fit" | "scale";
}

$("stl-heights").addEventListener("change", () => {
  const scaled = stlHeights() === "scale";
  $("stl-fit-params").hidden = scaled;
  $("stl-scale-params").hidden = !scaled;
});

function uploadQuery(kind: "image" | "stl", file: File): Record<string, string> {
  const q: Record<string, string> = { name: file.name, schedule: schedule(), clip: String(clipping()) };
  if (kind === "image") {
    const [low, high] = ordered("image-low", "image-high");
    Object.assign(q, { low_mm: String(low), high_mm: String(high), invert: String($<HTMLInputElement>("image-invert").checked) });
  } else {
    const heights = stlHeights();
    Object.assign(q, { units: $<HTMLSelectElement>("stl-units").value,
                       fit: heights === "auto" ? "auto" : String(heights === "fit"),
                       invert: String($<HTMLInputElement>("stl-invert").checked) });
    if (heights !== "scale") {
      const [low, high] = ordered("stl-low", "stl-high");
      Object.assign(q, { low_mm: String(low), high_mm: String(high) });
    } else {
      Object.assign(q, { scale: String(numberOf("stl-scale")), offset_mm: String(numberOf("stl-offset")) });
    }
  }
  return q;
}

for (const [id, kind] of [["image-file", "image"], ["stl-file", "stl"]] as const) {
  $<HTMLInputElement>(id).addEventListener("change", async (e) => {
    const input = e.target as HTMLInputElement;
    const file = input.files?.[0];
    if (!file) return;
    const type = file.type || "application/octet-stream";
    const path = kind === "image" ? "/api/shape/image" : "/api/shape/stl";
    const hint = kind === "stl" && stlHeights() === "scale"
      ? "With heights scaled, check the file units (mm or m), the scale and the offset; fitted heights fit a mesh to the stroke."
      : "";
    await showShape(() => call("POST", apiUrl(path, uploadQuery(kind, file)), file, type), `Could not display ${file.name}`,
                    file.name, hint);
    input.value = ""; // the same file can be chosen again, and a refused one is not left named
  });
}

/** The local date and time as a file name takes it: 2025-03-14-093015. */
function fileStamp(when = new Date()): string {
  const two = (n: number) => String(n).padStart(2, "0");
  return `${when.getFullYear()}-${two(when.getMonth() + 1)}-${two(when.getDate())}-` +
    `${two(when.getHours())}${two(when.getMinutes())}${two(when.getSeconds())}`;
}

/** Point a download link at the surface `source` as STL, named for what it is and when it was saved. */
function stlLink(a: HTMLAnchorElement, source: string, what: string, units: string): void {
  const filename = `digital-clay-${what}-${fileStamp()}${units === "mm" ? "" : `-${units}`}.stl`;
  a.href = apiUrl("/api/shape.stl", { source, units, filename });
  a.download = filename;
}

function saveLinks(): void {
  const units = $<HTMLSelectElement>("save-units").value;
  for (const source of ["target", "measured"]) stlLink($<HTMLAnchorElement>(`save-${source}`), source, source, units);
}
$("save-units").addEventListener("change", saveLinks);
// Named when clicked (before the browser follows the link), so the time is the save's.
for (const source of ["target", "measured"]) $(`save-${source}`).addEventListener("click", saveLinks);
saveLinks();

// --- mode, stop, view, recording ---------------------------------------------------------

function stopAll(): void {
  press = null;
  run(() => call("POST", "/api/stop"), "Could not stop");
}

$("stop-all").addEventListener("click", stopAll);
document.addEventListener("keydown", (e) => {
  if (e.key === "Escape" && !$<HTMLFieldSetElement>("controls").disabled) stopAll();
});

$("mode").addEventListener("change", (e) => run(() => call("PUT", "/api/mode", { mode: (e.target as HTMLSelectElement).value })));

// --- haptics and the finger ------------------------------------------------------------------

const haptic = new HapticPanel({
  async apply(method, path, body, what) {
    const ok = await run(() => call(method, path, body), what);
    if (ok) clearMessage();
    return ok;
  },
  message: showMessage,
  selected: () => pinXY(selected),
});

const deviceLink = new LinkPanel({
  async clearFault() {
    try {
      const answer = await call("POST", "/api/device/clear-fault");
      return answer.result ?? {};
    } catch (e) {
      showMessage(`Could not clear the device's fault: ${String((e as Error).message ?? e)}`);
      return null;
    }
  },
  message: showMessage,
});

/** The finger panel: the Press/Lift button and what the finger does, from the server's state. */
function showFinger(t: Telemetry): void {
  const f = t.finger;
  const [x, y] = pinXY(selected);
  const button = $("press-toggle");
  button.textContent = f ? "Lift the finger" : `Press pin (${x}, ${y})`;
  button.classList.toggle("pressing", f !== null);
  $("finger-panel").classList.toggle("pressing", f !== null);
  const state = $("press-state");
  if (f) {
    const [fx, fy] = f.pins[0];
    // A drag in the rigid mode presses by depth; the slider's force is the button's push.
    state.textContent = f.force_n !== null ? `pushing ${f.force_n.toFixed(2)} N on pin (${fx}, ${fy})`
      : `pressing ${fmt(f.depth_mm, 1)} mm into pin (${fx}, ${fy}) by the drag (the force above is the button's)`;
    state.className = "pending";
  } else {
    state.textContent = device?.simulated ? "not pressing" : "no simulated finger on hardware";
    state.className = "dim";
  }
}

$("press-toggle").addEventListener("click", () => {
  if (replay) {
    showMessage("A recording is being replayed: choose Back to live to press pins.");
    return;
  }
  if (latest?.finger || press) lift();
  else startForcePress(selected);
});

function showSliderForce(): void {
  $("press-force-value").textContent = `${sliderForce().toFixed(2)} N`;
}

$("press-force").addEventListener("input", () => {
  showSliderForce();
  if (press?.kind !== "force") return;
  press.forceN = sliderForce();
  press.pending = true;
  if (performance.now() - press.sentAt > 1000 / PRESS_RATE_HZ) sendPress();
});
$("press-force").addEventListener("change", () => {
  showSliderForce();
  if (press?.kind !== "force") return;
  press.forceN = sliderForce();
  sendPress(); // the value let go at is always sent
});
showSliderForce();
$("fd-clear").addEventListener("click", () => fdPlot?.clear());
const mouldedLink = () => stlLink($<HTMLAnchorElement>("save-moulded"), "measured", "moulded", "mm");
$("save-moulded").addEventListener("click", mouldedLink);
mouldedLink();

function swatch(kind: "bar" | "box", background: string): HTMLElement {
  const el = document.createElement("span");
  el.className = `swatch ${kind}`;
  el.style.background = background;
  return el;
}

function text(s: string): Text {
  return document.createTextNode(s);
}

function setColourBy(by: ColourBy): void {
  if (scene) {
    scene.colourBy = by;
    const frame = shownFrame();
    if (frame) scene.update(frame); // recolour now, not at the next frame
  }
  const legend = $("colour-legend");
  const stroke = device?.stroke_mm ?? 48;
  switch (by) {
    case "height":
      legend.replaceChildren(text("0 mm"), swatch("bar", `linear-gradient(to right, ${PALETTE.low}, ${PALETTE.high})`),
                             text(`${stroke.toFixed(0)} mm (full stroke)`));
      break;
    case "force":
      legend.replaceChildren(text("0 N"), swatch("bar", `linear-gradient(to right, ${PALETTE.idle}, ${PALETTE.force})`),
                             text(`≥ ${FORCE_FULL_N} N (true force in simulation, else the estimate)`));
      break;
    case "contact":
      legend.replaceChildren(swatch("box", PALETTE.contact), text("in contact"), swatch("box", PALETTE.idle), text("no contact"));
      break;
    case "hot":
      legend.replaceChildren(swatch("box", PALETTE.hot), text("hot area (held by the surface level)"),
                             swatch("box", PALETTE.idle), text("outside"));
      break;
  }
  legend.dataset.by = by;
  const frame = shownFrame();
  if (topView && frame) updateTopView(frame);
}
$("observer").addEventListener("change", () => select(selected));
$("colour-by").addEventListener("change", (e) => setColourBy((e.target as HTMLSelectElement).value as ColourBy));
setColourBy("height");

$<HTMLAnchorElement>("record-download").href = apiUrl("/api/recording.parquet");
$("record-start").addEventListener("click", () => run(() => call("POST", "/api/recording/start"), "Could not start recording"));
$("record-stop").addEventListener("click", () => run(() => call("POST", "/api/recording/stop"), "Could not stop recording"));

/** A telemetry frame with its pin arrays as plain arrays (null where there is no value). */
function plainFrame(t: Telemetry): Record<string, unknown> {
  const plain = (a: ArrayLike<number> | null, bool = false) =>
    a && Array.from(a, (v) => (bool ? v === 1 : Number.isFinite(v) ? v : null));
  return { ...t, heights_mm: plain(t.heights_mm), target_mm: plain(t.target_mm), velocity_mm_s: plain(t.velocity_mm_s),
           force_n: plain(t.force_n), true_force_n: plain(t.true_force_n), contact: plain(t.contact, true),
           hot_area: plain(t.hot_area, true), force_valid: plain(t.force_valid, true),
           touch_sensed: plain(t.touch_sensed ?? null, true) };
}

/** Hooks for the browser tests: what is drawn, where a pin is on screen. */
function exposeForTests(): void {
  (window as any).digitalClay = {
    pinCount: () => scene?.count ?? 0,
    renderedHeightsMm: () => scene?.renderedHeightsMm() ?? [],
    pinScreenPosition: (i: number) => scene?.pinScreenPosition(i),
    renderedTargetsMm: () => scene?.renderedTargetsMm() ?? [],
    renderedColours: () => scene?.renderedColours() ?? [],
    outlinedPin: () => scene?.outlinedPin() ?? null,
    cameraView: () => scene?.cameraView() ?? [],
    selectedPin: () => selected,
    /** Select pin (x, y), as a click on it does. */
    selectPin: (x: number, y: number) => select(x + (device?.cols ?? 1) * y),
    plotAxes: () => plots?.axes() ?? [],
    plotLatest: () => plots?.latest() ?? {},
    plotTime: () => plots?.time() ?? null,
    forcePlot: () => fdPlot?.state() ?? null,
    replayState: () => replay && { time_s: replay.t, index: replay.index, playing: replay.playing,
                                   frameTimeS: replay.data.time_s[replay.index], heightsMm: replay.data.heights_mm[replay.index] },
    /** The live frame last drawn, as the JSON telemetry has it: plain arrays, null where there is no value. */
    latest: () => drawn && plainFrame(drawn),
    /** The device as the server's hello described it. */
    device: () => device,
    /** The pin numbers drawn over the 3D view, with their page positions. */
    pinNumbers: () => scene?.pinNumbers() ?? [],
    /** Telemetry received: frames, bytes, the last frame's size, decoding and showing time (ms). */
    telemetryStats: () => ({ ...link.stats }),
    /** Frames the 3D view has rendered, and the time spent in them, ms. */
    renderStats: () => scene?.renderStats() ?? { frames: 0, ms: 0, calls: 0 },
    /** Render the next frame whether or not anything changed. */
    invalidate: () => scene?.invalidate(),
    /** The remote manipulator's panel: the state drawn and each avatar pin's drawn height (mm). */
    teleop: () => teleop?.testState() ?? null,
  };
}
