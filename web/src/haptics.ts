// The haptic panel: the haptic mode and the material with their parameters, as inputs built from
// the server's catalog. The catalog and the API are SI; the inputs show the units a person reads
// (mm, mm/s, g, psi; N/m and N·s/m as they are) and convert at the edge.

import type { HapticChoice, HapticParam, HapticState, Hello, Telemetry } from "./api";
import { readNumber } from "./fields";

const PSI_PA = 6894.757;

/** How a catalog unit is shown: the unit written and the factor from SI to it. */
const VIEW: Record<string, { unit: string; scale: number }> = {
  m: { unit: "mm", scale: 1e3 },
  "m/s": { unit: "mm/s", scale: 1e3 },
  kg: { unit: "g", scale: 1e3 },
  Pa: { unit: "psi", scale: 1 / PSI_PA },
  "N s/m": { unit: "N·s/m", scale: 1 },
  "1": { unit: "fraction", scale: 1 },
};

export function viewOf(unit: string): { unit: string; scale: number } {
  return VIEW[unit] ?? { unit, scale: 1 };
}

/** A value in the unit shown, to four significant digits. */
export function shown(si: number, unit: string): number {
  return Number((si * viewOf(unit).scale).toPrecision(4));
}

/** A parameter's name as a label: without a unit it carries (hold_s, filter_hz), underscores as spaces. */
function label(name: string, unit = ""): string {
  const suffix = `_${unit.toLowerCase()}`;
  const base = unit && unit !== "1" && name.toLowerCase().endsWith(suffix) ? name.slice(0, -suffix.length) : name;
  return base.replace(/_/g, " ");
}

/** "hold 1 s · rest 20 mm · passivity on": parameters as a person reads them. */
export function describeParams(spec: HapticChoice | undefined, params: Record<string, number | boolean>): string {
  if (!spec || !spec.params.length) return "no parameters";
  return spec.params.map((p) => {
    const v = params[p.name];
    if (p.unit === "flag") return `${label(p.name)} ${v ? "on" : "off"}`;
    const unit = viewOf(p.unit).unit;
    return `${label(p.name, p.unit)} ${shown(Number(v), p.unit)}${unit === "fraction" ? "" : ` ${unit}`}`;
  }).join(" · ");
}

/** Build the inputs of `spec`'s parameters into `box` (label, input with its unit, range). */
function buildParams(box: HTMLElement, prefix: string, spec: HapticChoice | undefined,
                     values: Record<string, number | boolean> | null, onEnter: () => void): void {
  box.replaceChildren();
  if (!spec || !spec.params.length) {
    const none = document.createElement("div");
    none.className = "dim span3";
    none.textContent = "no parameters";
    box.append(none);
    return;
  }
  for (const p of spec.params) {
    const id = `${prefix}-${p.name}`;
    const name = document.createElement("label");
    name.htmlFor = id;
    name.textContent = label(p.name, p.unit);
    name.title = p.doc;
    const input = document.createElement("input");
    input.id = id;
    input.dataset.param = p.name;
    input.dataset.unit = p.unit;
    input.title = p.doc;
    const cell = document.createElement("span");
    const range = document.createElement("span");
    range.className = "dim range";
    const value = values?.[p.name] ?? p.default;
    if (p.unit === "flag") {
      input.type = "checkbox";
      input.checked = Boolean(value);
      cell.append(input);
      range.textContent = "on / off";
    } else {
      const view = viewOf(p.unit);
      Object.assign(input, { type: "number", step: "any", min: String(shown(p.min, p.unit)), max: String(shown(p.max, p.unit)),
                             value: String(shown(Number(value), p.unit)) });
      cell.append(input, view.unit === "fraction" ? "" : ` ${view.unit}`);
      range.textContent = `${shown(p.min, p.unit)}–${shown(p.max, p.unit)}`;
      input.title = `${p.doc} (${range.textContent}${view.unit === "fraction" ? "" : ` ${view.unit}`})`;
      input.addEventListener("keydown", (e) => {
        if (e.key === "Enter") onEnter();
      });
    }
    box.append(name, cell, range);
  }
}

/** The parameters in `box` in SI, or what is wrong with one ("mass needs a number", one out of
 * its range in the unit shown). */
function readParams(box: HTMLElement, spec: HapticChoice | undefined): Record<string, number | boolean> | string {
  const out: Record<string, number | boolean> = {};
  for (const input of box.querySelectorAll<HTMLInputElement>("input[data-param]")) {
    const p = spec?.params.find((q) => q.name === input.dataset.param) as HapticParam;
    if (p.unit === "flag") {
      out[p.name] = input.checked;
      continue;
    }
    const view = viewOf(p.unit);
    try {
      out[p.name] = readNumber(input, label(p.name, p.unit), view.unit === "fraction" ? "" : view.unit) / view.scale;
    } catch (e) {
      return (e as Error).message;
    }
  }
  return out;
}

export interface HapticHooks {
  /** Call the API; false (and the error shown) when it refuses. */
  apply(method: string, path: string, body: object, what: string): Promise<boolean>;
  /** Show a message (a form that cannot be sent). */
  message(text: string): void;
  /** The selected pin, (x, y). */
  selected(): [number, number];
}

const $ = <T extends HTMLElement = HTMLElement>(id: string) => document.getElementById(id) as T;

export class HapticPanel {
  private modes: HapticChoice[] = [];
  private materials: HapticChoice[] = [];
  private state: HapticState | null = null;
  private built = { mode: "", material: "" };

  constructor(private hooks: HapticHooks) {
    $("haptic-mode").addEventListener("change", () => this.showModeParams());
    $("material").addEventListener("change", () => this.showMaterialParams());
    $("haptic-apply").addEventListener("click", () => this.applyMode());
    $("material-apply").addEventListener("click", () => this.applyMaterial());
    $("material-region").addEventListener("change", () => this.showRegion());
  }

  setUp(hello: Hello): void {
    this.modes = hello.haptic_modes;
    this.materials = hello.materials;
    for (const [id, choices] of [["haptic-mode", this.modes], ["material", this.materials]] as const) {
      const el = $<HTMLSelectElement>(id);
      const current = el.value;
      el.replaceChildren(...choices.map((c) => new Option(c.name, c.name)));
      if (current && choices.some((c) => c.name === current)) el.value = current;
      el.title = choices.map((c) => `${c.name}: ${c.description}`).join("\n");
    }
    const rows = hello.device.rows, cols = hello.device.cols;
    for (const [id, max] of [["region-x", cols - 1], ["region-y", rows - 1], ["region-w", cols], ["region-h", rows]] as const) {
      $<HTMLInputElement>(id).max = String(max);
    }
    this.built = { mode: "", material: "" };
    this.showModeParams();
    this.showMaterialParams();
  }

  private spec(kind: "mode" | "material", name: string): HapticChoice | undefined {
    return (kind === "mode" ? this.modes : this.materials).find((c) => c.name === name);
  }

  /** The inputs of the mode chosen: its values in force if it is the one in force, else its defaults. */
  private showModeParams(): void {
    const name = $<HTMLSelectElement>("haptic-mode").value;
    const values = this.state && this.state.mode === name ? this.state.params : null;
    buildParams($("haptic-params"), "hp", this.spec("mode", name), values, () => this.applyMode());
    this.built.mode = name;
    this.showHelp();
  }

  private showMaterialParams(): void {
    const name = $<HTMLSelectElement>("material").value;
    const last = this.state ? [...this.state.regions].reverse().find((r) => r.material === name) : undefined;
    buildParams($("material-params"), "mp", this.spec("material", name), last?.params ?? null, () => this.applyMaterial());
    this.built.material = name;
    this.showHelp();
  }

  private showRegion(): void {
    $("material-rect").hidden = $<HTMLSelectElement>("material-region").value !== "rect";
    this.showHelp();
  }

  private async applyMode(): Promise<void> {
    const mode = $<HTMLSelectElement>("haptic-mode").value;
    const params = readParams($("haptic-params"), this.spec("mode", mode));
    if (typeof params === "string") {
      this.hooks.message(`Could not set the haptic mode ${mode}: ${params}`);
      return;
    }
    await this.hooks.apply("PUT", "/api/haptic", { mode, params }, `Could not set the haptic mode ${mode}`);
  }

  private region(): { x: number; y: number; width: number; height: number } | null {
    const which = $<HTMLSelectElement>("material-region").value;
    if (which === "pin") {
      const [x, y] = this.hooks.selected();
      return { x, y, width: 1, height: 1 };
    }
    if (which === "rect") {
      const n = (id: string, name: string) => Math.round(readNumber($<HTMLInputElement>(id), `the rectangle's ${name}`, "pins"));
      return { x: n("region-x", "x"), y: n("region-y", "y"), width: n("region-w", "width"), height: n("region-h", "height") };
    }
    return null;
  }

  private async applyMaterial(): Promise<void> {
    const material = $<HTMLSelectElement>("material").value;
    const params = readParams($("material-params"), this.spec("material", material));
    if (typeof params === "string") {
      this.hooks.message(`Could not give the material ${material}: ${params}`);
      return;
    }
    let region: ReturnType<HapticPanel["region"]>;
    try {
      region = this.region();
    } catch (e) {
      this.hooks.message(`Could not give the material ${material}: ${(e as Error).message}`);
      return;
    }
    await this.hooks.apply("PUT", "/api/material", region ? { material, params, region } : { material, params },
                           `Could not give the material ${material}`);
  }

  /** Follow the haptic state in force (every frame). */
  update(t: Telemetry): void {
    const first = this.state === null;
    const changed = first || JSON.stringify(this.state) !== JSON.stringify(t.haptic);
    this.state = t.haptic;
    const modeEl = $<HTMLSelectElement>("haptic-mode");
    if (first && document.activeElement !== modeEl) modeEl.value = t.haptic.mode;
    if (changed && modeEl.value === t.haptic.mode && !$("haptic-params").contains(document.activeElement)) this.showModeParams();
    const now = $("haptic-now");
    const name = document.createElement("b");
    name.textContent = t.haptic.mode;
    now.replaceChildren(name, ` — ${describeParams(this.spec("mode", t.haptic.mode), t.haptic.params)}`);
    now.dataset.mode = t.haptic.mode;
    const pending = $("haptic-pending");
    pending.hidden = modeEl.value === t.haptic.mode;
    pending.textContent = `The form shows ${modeEl.value}: Apply to switch to it.`;
    document.body.dataset.haptic = t.haptic.mode;
    this.showRegions(t);
    this.showHelp();
  }

  private showRegions(t: Telemetry): void {
    const REGIONS_LISTED = 4;
    const cols = Number($<HTMLInputElement>("region-w").max), rows = Number($<HTMLInputElement>("region-h").max);
    const parts = t.haptic.regions.map((r) => {
      const g = r.region;
      const where = g.x === 0 && g.y === 0 && g.width === cols && g.height === rows ? "everywhere"
        : g.width === 1 && g.height === 1 ? `pin (${g.x}, ${g.y})` : `(${g.x}, ${g.y}) ${g.width}×${g.height}`;
      return `${r.material} ${where}`;
    });
    // Many regions (a remote's model gives each pin its own) are told by material, not one by one.
    const counts = new Map<string, number>();
    for (const r of t.haptic.regions) counts.set(r.material, (counts.get(r.material) ?? 0) + 1);
    const told = parts.length <= REGIONS_LISTED ? parts.join(", then ")
      : [...counts].map(([m, n]) => `${m} in ${n} regions`).join(", ") + " (hover for each)";
    const el = $("material-now");
    el.textContent = `On the surface: ${told} · pin (${t.pin.x}, ${t.pin.y}): ${t.pin.material}`;
    el.title = t.haptic.regions.map((r) => `${r.material} at (${r.region.x}, ${r.region.y}) ${r.region.width}×${r.region.height}: ` +
      describeParams(this.spec("material", r.material), r.params)).join("\n");
  }

  private showHelp(): void {
    const mode = this.spec("mode", $<HTMLSelectElement>("haptic-mode").value);
    $("haptic-help").textContent = [mode?.description, mode?.resists].filter(Boolean).join(" ");
    const material = this.spec("material", $<HTMLSelectElement>("material").value);
    const inForce = this.state?.mode;
    const felt = inForce === "admittance" ? "Felt now: the haptic mode is admittance."
      : `Not felt now: the haptic mode is ${inForce ?? "…"}${inForce === "rigid" ? " (the shape is held)"
        : inForce ? " (it renders its own spring)" : ""}; materials are felt in admittance.`;
    const note = document.createElement("span");
    note.className = inForce === "admittance" ? "" : "warn-note";
    note.textContent = felt;
    $("material-help").replaceChildren(`${material?.description ?? ""} `, note);
  }
}
