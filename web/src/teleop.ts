// The remote manipulator's panel (dclay teleop): the MuJoCo scene drawn from its geometry and the
// poses the server relays (no rendering on the server), the link's state, the carriage's
// controls, and each avatar pin's force — a grid of every pin and a plot of the selected one's.
// Hidden on a server that is not teleoperating (GET /api/teleop answers active: false).
//
// The scene is drawn in MuJoCo's own frame (z up, mm) inside a group turned so that its z is
// three.js' y; poses (position mm, quaternion w x y z) are applied as they come.

import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import { apiUrl, call } from "./api";
import { axisRange, decimals, ticks } from "./plots";

/** How often the panel asks for the scene, ms. */
const POLL_MS = 100;
/** The force that saturates an avatar pin's colour, N. */
const FORCE_FULL_N = 1.0;
/** How much of the selected pin's force the plot keeps, s. */
const PLOT_S = 10;
const PLOT_HEIGHT_PX = 150;
const MARGIN = { left: 50, right: 10, top: 8, bottom: 34 };

export interface TeleopGeom {
  id: number;
  name: string;
  type: "box" | "sphere" | "cylinder" | "capsule" | "plane" | "ellipsoid";
  size_mm: number[];
  rgba: number[];
  /** The avatar pin the shape belongs to, [x, y], or null. */
  pin: number[] | null;
}

export interface TeleopScene {
  time_s: number;
  carriage_mm: number[];
  poses: Record<string, number[]>;
  heights_mm: number[];
  forces_n: number[];
  touched: number[][];
}

export interface TeleopState {
  active: boolean;
  remote: string | null;
  connected: boolean;
  message: string;
  lost_for_s: number;
  losses: number;
  scene_name: string | null;
  carriage_range_mm: number[][] | null;
  scene: TeleopScene | null;
  rendered_n_per_m: number[] | null;
  real_time_factor: number | null;
}

export interface TeleopHooks {
  /** The pin selected on the clay, [x, y]. */
  selected(): [number, number];
  message(text: string): void;
}

const $ = (id: string) => document.getElementById(id) as HTMLElement;

const idle = new THREE.Color("#c9ced6");
const pressing = new THREE.Color("#e03131");

function meshOf(g: TeleopGeom): THREE.Mesh {
  const [a, b, c] = g.size_mm;
  let geometry: THREE.BufferGeometry;
  switch (g.type) {
    case "box":
      geometry = new THREE.BoxGeometry(2 * a, 2 * b, 2 * c);
      break;
    case "sphere":
      geometry = new THREE.SphereGeometry(a, 32, 16);
      break;
    case "ellipsoid":
      geometry = new THREE.SphereGeometry(1, 32, 16).scale(a, b, c);
      break;
    case "cylinder": // MuJoCo's axis is the geom's z; three.js' is y
      geometry = new THREE.CylinderGeometry(a, a, 2 * b, 20).rotateX(Math.PI / 2);
      break;
    case "capsule":
      geometry = new THREE.CapsuleGeometry(a, 2 * b, 6, 16).rotateX(Math.PI / 2);
      break;
    case "plane":
      geometry = new THREE.PlaneGeometry(2 * a, 2 * b);
      break;
    default:
      geometry = new THREE.BufferGeometry(); // a type this page does not draw
  }
  const [r, gr, bl, alpha] = g.rgba;
  const material = new THREE.MeshStandardMaterial({ color: new THREE.Color(r, gr, bl), transparent: alpha < 1,
                                                    opacity: alpha, side: g.type === "plane" ? THREE.DoubleSide : THREE.FrontSide });
  return new THREE.Mesh(geometry, material);
}

export class TeleopPanel {
  private renderer: THREE.WebGLRenderer | null = null;
  private scene = new THREE.Scene();
  private world = new THREE.Group();
  private camera = new THREE.PerspectiveCamera(40, 1.6, 1, 5000);
  private controls: OrbitControls | null = null;
  private meshes = new Map<number, { mesh: THREE.Mesh; pin: [number, number] | null }>();
  private cols = 1;
  private rows = 1;
  /** The last state heard, and the selected pin's force over time (s, N). */
  state: TeleopState | null = null;
  private series: { t: number; f: number }[] = [];
  private seriesPin: [number, number] | null = null;
  private plot = document.createElement("canvas");
  private plotStatus = document.createElement("div");
  private grid = document.createElement("table");
  private timer: number | null = null;
  private framed = false;
  /** The scene the meshes are of, and whether its geometry is being asked. */
  private sceneName: string | null = null;
  private loading = false;

  constructor(private hooks: TeleopHooks) {}

  /** Ask whether the server teleoperates; if it does, show the panel and start polling. */
  async start(rows: number, cols: number): Promise<void> {
    this.rows = rows;
    this.cols = cols;
    const state: TeleopState = await call("GET", apiUrl("/api/teleop"));
    if (!state.active) return; // not teleoperating: the panel stays hidden
    $("teleop").hidden = false;
    this.timer = window.setInterval(() => this.poll(), POLL_MS);
    this.build();
    this.show(state);
  }

  private build(): void {
    const view = $("tp-view");
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
    view.append(this.renderer.domElement);
    this.scene.background = new THREE.Color("#15181d");
    this.scene.add(new THREE.HemisphereLight("#ffffff", "#404550", 1.6));
    const sun = new THREE.DirectionalLight("#ffffff", 1.6);
    sun.position.set(150, 300, 200);
    this.scene.add(sun);
    this.world.rotation.x = -Math.PI / 2; // MuJoCo's z up is three.js' y up
    this.scene.add(this.world);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.addEventListener("change", () => this.render());
    new ResizeObserver(() => this.resize()).observe(view);
    const plotBox = $("tp-plot");
    const title = document.createElement("div");
    title.className = "u-title";
    title.textContent = "Remote force on the selected pin, N";
    this.plot.style.width = "100%";
    this.plot.style.height = `${PLOT_HEIGHT_PX}px`;
    this.plotStatus.className = "fd-status";
    this.plotStatus.id = "tp-plot-status";
    plotBox.append(title, this.plot, this.plotStatus);
    this.grid.id = "tp-forces";
    $("tp-grid").append(this.grid);
    for (let y = this.rows - 1; y >= 0; y--) {
      const tr = this.grid.insertRow();
      for (let x = 0; x < this.cols; x++) {
        const td = tr.insertCell();
        td.dataset.pin = `${x},${y}`;
        td.title = `avatar pin (${x}, ${y}): the force on its tip, N`;
      }
    }
    $("tp-move").addEventListener("click", () => this.move());
    for (const button of document.querySelectorAll<HTMLButtonElement>("#teleop [data-nudge]")) {
      button.addEventListener("click", () => this.nudge(button.dataset.nudge!));
    }
    void this.loadGeometry();
  }

  private async loadGeometry(): Promise<void> {
    if (this.loading) return;
    this.loading = true;
    let geoms: TeleopGeom[];
    try {
      geoms = await call("GET", apiUrl("/api/teleop/geometry"));
    } catch {
      this.loading = false;
      window.setTimeout(() => void this.loadGeometry(), 1000); // the remote has not answered yet
      return;
    }
    this.loading = false;
    this.sceneName = this.state?.scene_name ?? null;
    for (const g of geoms) {
      const mesh = meshOf(g);
      this.world.add(mesh);
      this.meshes.set(g.id, { mesh, pin: g.pin ? [g.pin[0], g.pin[1]] : null });
    }
    if (this.state) this.place(this.state);
  }

  private async poll(): Promise<void> {
    let state: TeleopState;
    try {
      state = await call("GET", apiUrl("/api/teleop"));
    } catch {
      this.showLink(null);
      return;
    }
    this.show(state);
  }

  private show(state: TeleopState): void {
    this.state = state;
    if (state.scene_name && this.sceneName !== null && state.scene_name !== this.sceneName) {
      // Another scene behind the same name: draw it afresh.
      for (const { mesh } of this.meshes.values()) this.world.remove(mesh);
      this.meshes.clear();
      this.framed = false;
      this.sceneName = null;
      void this.loadGeometry();
    }
    this.showLink(state);
    $("tp-scene").textContent = state.scene_name ?? "…";
    const range = state.carriage_range_mm;
    if (range) {
      $("tp-range").textContent = `range x ${range[0][0]}…${range[0][1]}, y ${range[1][0]}…${range[1][1]}, `
        + `z ${range[2][0]}…${range[2][1]} mm`;
    }
    if (state.scene) {
      this.place(state);
      this.showForces(state.scene);
      const c = state.scene.carriage_mm;
      $("tp-carriage").textContent = `carriage at (${c.map((v) => v.toFixed(0)).join(", ")}) mm`;
      for (const [i, axis] of ["x", "y", "z"].entries()) {
        const input = $(`tp-${axis}`) as HTMLInputElement;
        if (document.activeElement !== input && input.value === "") input.value = c[i].toFixed(0);
      }
    }
  }

  private showLink(state: TeleopState | null): void {
    const chip = $("tp-link");
    const ok = state?.connected ?? false;
    chip.className = `flag${ok ? "" : " bad"}`;
    chip.textContent = ok ? "LINKED" : "LINK LOST";
    const rtf = state?.real_time_factor;
    $("tp-note").textContent = !state ? "the server cannot be reached"
      : ok ? (rtf ? `remote at ${rtf.toFixed(2)}× real time` : "")
      : `${state.message || "the remote is not heard"}: the clay holds its shape, touched pins rigid`;
  }

  private place(state: TeleopState): void {
    const scene = state.scene;
    if (!scene) return;
    for (const [id, { mesh, pin }] of this.meshes) {
      const pose = scene.poses[String(id)];
      if (!pose) continue;
      mesh.position.set(pose[0], pose[1], pose[2]);
      mesh.quaternion.set(pose[4], pose[5], pose[6], pose[3]);
      if (pin) {
        const f = scene.forces_n[pin[1] * this.cols + pin[0]] ?? 0;
        (mesh.material as THREE.MeshStandardMaterial).color.lerpColors(idle, pressing, Math.min(Math.max(f / FORCE_FULL_N, 0), 1));
      }
    }
    if (!this.framed && this.meshes.size) {
      const c = scene.carriage_mm;
      // Look at the pins' tips from the front, a little above, in three.js' frame.
      const target = new THREE.Vector3(c[0], c[2] - 45, -c[1]);
      this.camera.position.set(c[0] + 70, c[2] + 25, -c[1] + 150);
      this.controls?.target.copy(target);
      this.controls?.update();
      this.framed = true;
    }
    this.render();
  }

  private showForces(scene: TeleopScene): void {
    for (const td of this.grid.querySelectorAll<HTMLTableCellElement>("td")) {
      const [x, y] = td.dataset.pin!.split(",").map(Number);
      const f = scene.forces_n[y * this.cols + x] ?? 0;
      td.textContent = f.toFixed(2);
      td.classList.toggle("pressed", scene.touched.some(([tx, ty]) => tx === x && ty === y));
    }
    const pin = this.hooks.selected();
    if (!this.seriesPin || this.seriesPin[0] !== pin[0] || this.seriesPin[1] !== pin[1]) {
      this.series = [];
      this.seriesPin = pin;
    }
    const last = this.series[this.series.length - 1];
    if (last && scene.time_s < last.t) this.series = []; // a new remote
    if (!last || scene.time_s > last.t) this.series.push({ t: scene.time_s, f: scene.forces_n[pin[1] * this.cols + pin[0]] ?? 0 });
    while (this.series.length && this.series[0].t < scene.time_s - PLOT_S) this.series.shift();
    const now = this.series[this.series.length - 1];
    const avatar = scene.heights_mm[pin[1] * this.cols + pin[0]];
    this.plotStatus.textContent = now && avatar !== undefined ? `avatar pin (${pin[0]}, ${pin[1]}): ${now.f.toFixed(2)} N at `
      + `${avatar.toFixed(1)} mm (heights as the clay counts them)` : "";
    this.drawPlot();
  }

  private drawPlot(): void {
    const c = this.plot;
    const w = c.clientWidth, h = c.clientHeight;
    if (!w || !h) return;
    const dpr = window.devicePixelRatio || 1;
    c.width = w * dpr;
    c.height = h * dpr;
    const g = c.getContext("2d")!;
    g.scale(dpr, dpr);
    g.clearRect(0, 0, w, h);
    const t1 = this.series.length ? this.series[this.series.length - 1].t : PLOT_S;
    const t0 = t1 - PLOT_S;
    const fMax = Math.max(0.2, ...this.series.map((p) => p.f));
    const [y0, y1] = axisRange(0, fMax, 0.2, 0);
    const px = (t: number) => MARGIN.left + ((t - t0) / PLOT_S) * (w - MARGIN.left - MARGIN.right);
    const py = (f: number) => h - MARGIN.bottom - ((f - y0) / (y1 - y0)) * (h - MARGIN.top - MARGIN.bottom);
    g.font = "11px system-ui, sans-serif";
    g.fillStyle = "#aab";
    g.strokeStyle = "#2a2f38";
    const yt = ticks(y0, y1);
    const yd = decimals(yt.length > 1 ? yt[1] - yt[0] : 0.1);
    g.textAlign = "right";
    for (const v of yt) {
      g.beginPath();
      g.moveTo(MARGIN.left, py(v));
      g.lineTo(w - MARGIN.right, py(v));
      g.stroke();
      g.fillText(v.toFixed(yd), MARGIN.left - 4, py(v) + 4);
    }
    g.textAlign = "center";
    for (let s = 0; s <= PLOT_S; s += 2) g.fillText(`${s - PLOT_S}`, px(t0 + s), h - MARGIN.bottom + 14);
    g.fillText("time, s (0: now)", (MARGIN.left + w - MARGIN.right) / 2, h - 6);
    g.save();
    g.translate(12, (MARGIN.top + h - MARGIN.bottom) / 2);
    g.rotate(-Math.PI / 2);
    g.fillText("force, N", 0, 0);
    g.restore();
    g.strokeStyle = "#e03131";
    g.lineWidth = 1.5;
    g.beginPath();
    this.series.forEach((p, i) => (i ? g.lineTo(px(p.t), py(p.f)) : g.moveTo(px(p.t), py(p.f))));
    g.stroke();
  }

  private resize(): void {
    const view = $("tp-view");
    const w = view.clientWidth, h = view.clientHeight;
    if (!this.renderer || !w || !h) return;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.render();
  }

  private render(): void {
    this.renderer?.render(this.scene, this.camera);
  }

  private async move(): Promise<void> {
    const value = (axis: string) => Number(($(`tp-${axis}`) as HTMLInputElement).value);
    const [x, y, z] = ["x", "y", "z"].map(value);
    const empty = ["x", "y", "z"].filter((a) => ($(`tp-${a}`) as HTMLInputElement).value.trim() === "");
    if (empty.length || ![x, y, z].every(Number.isFinite)) {
      this.hooks.message(`carriage ${empty.join(", ") || "position"} needs a number, mm`);
      return;
    }
    try {
      await call("PUT", apiUrl("/api/teleop/carriage"), { x_mm: x, y_mm: y, z_mm: z });
    } catch (e) {
      this.hooks.message(e instanceof Error ? e.message : String(e));
    }
  }

  private nudge(what: string): void {
    const axis = what[0];
    const input = $(`tp-${axis}`) as HTMLInputElement;
    input.value = String((Number(input.value) || 0) + Number(what.slice(1)));
    void this.move();
  }

  /** For the browser tests: the state drawn, and each avatar pin's drawn height (mm above the floor). */
  testState(): { state: TeleopState | null; tipZ: Record<string, number> } {
    const tipZ: Record<string, number> = {};
    for (const { mesh, pin } of this.meshes.values()) {
      if (pin) tipZ[`${pin[0]},${pin[1]}`] = mesh.position.z;
    }
    return { state: this.state, tipZ };
  }

  stop(): void {
    if (this.timer !== null) window.clearInterval(this.timer);
  }
}
