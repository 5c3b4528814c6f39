// The pins in 3D: one instanced mesh for the pins, one for the ghost of the target surface.
// Scene units are millimetres; pin (x, y) stands at X = x·pitch, Z = −y·pitch (row 0 nearest
// the viewer), heights go up +Y.

import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import type { DeviceInfo, Telemetry } from "./api";

export type ColourBy = "height" | "force" | "contact" | "hot";

/** Stub of a pin at the bottom stop that stays visible, mm. */
const STUB_MM = 1.5;
/** Force that saturates the force colour, N. */
export const FORCE_FULL_N = 3.0;
/** Pointer travel, px, below which a press on a pin is a click (select) rather than a drag (press). */
const CLICK_SLOP_PX = 4;

/** The colours of the view, shared with the legend and the top view. */
export const PALETTE = {
  low: "#2b4c7e",
  high: "#f2c14e",
  idle: "#8a94a6",
  contact: "#ff7a1a",
  hot: "#d6336c",
  force: "#e03131",
  outline: "#ffffff",
};

const lowColour = new THREE.Color(PALETTE.low);
const highColour = new THREE.Color(PALETTE.high);
const idleColour = new THREE.Color(PALETTE.idle);
const contactColour = new THREE.Color(PALETTE.contact);
const hotColour = new THREE.Color(PALETTE.hot);
const forceColour = new THREE.Color(PALETTE.force);

/** Colour of pin `i` in frame `t` when colouring by `by` (`stroke_mm`: the full-stroke height). */
export function pinColour(t: Telemetry, i: number, by: ColourBy, strokeMm: number, out = new THREE.Color()): THREE.Color {
  switch (by) {
    case "height":
      return out.lerpColors(lowColour, highColour, Math.min(Math.max(t.heights_mm[i] / strokeMm, 0), 1));
    case "force": {
      const f = t.true_force_n ? t.true_force_n[i] : t.force_n[i];
      return out.lerpColors(idleColour, forceColour, Math.min(Math.max(f / FORCE_FULL_N, 0), 1));
    }
    case "contact":
      return out.copy(t.contact[i] ? contactColour : idleColour);
    case "hot":
      return out.copy(t.hot_area[i] ? hotColour : idleColour);
  }
}

export interface PinEvents {
  /** Pin `index` was clicked (pressed and let go without dragging). */
  select(index: number): void;
  /** A downward drag began on pin `index`. */
  start(index: number): void;
  /** The drag went `depthPx` pixels down from where it began. */
  move(depthPx: number): void;
  /** The drag ended. */
  end(): void;
}

/** Position and scale of every instance of `mesh`, decomposed from its instance matrices. */
function instanceTransforms(mesh: THREE.InstancedMesh): { position: THREE.Vector3; scale: THREE.Vector3 }[] {
  const m = new THREE.Matrix4();
  const rotation = new THREE.Quaternion();
  return Array.from({ length: mesh.count }, (_, i) => {
    const position = new THREE.Vector3();
    const scale = new THREE.Vector3();
    mesh.getMatrixAt(i, m);
    m.decompose(position, rotation, scale);
    return { position, scale };
  });
}

export class PinScene {
  readonly renderer: THREE.WebGLRenderer;
  private scene = new THREE.Scene();
  private camera: THREE.PerspectiveCamera;
  private controls: OrbitControls;
  private pins: THREE.InstancedMesh;
  private ghost: THREE.InstancedMesh;
  private heights: Float64Array;
  private matrix = new THREE.Matrix4();
  private colour = new THREE.Color();
  private raycaster = new THREE.Raycaster();
  private outline: THREE.Group;
  private pointer: { index: number; startX: number; startY: number; id: number; dragging: boolean } | null = null;
  colourBy: ColourBy = "height";
  /** The pin whose details are shown: outlined, in its own colour. */
  selected = 0;

  constructor(private container: HTMLElement, private device: DeviceInfo, private events: PinEvents) {
    const { rows, cols, pin_pitch_mm: pitch, stroke_mm: stroke } = device;
    const n = rows * cols;
    this.heights = new Float64Array(n);
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
    container.appendChild(this.renderer.domElement);
    this.scene.background = new THREE.Color(0x14171c);

    // Frame the whole array at full stroke: its bounding sphere fits the field of view.
    const span = Math.max(rows, cols) * pitch;
    const radius = 0.5 * Math.hypot(cols * pitch, rows * pitch, stroke);
    const fov = 40;
    const distance = (1.15 * radius) / Math.sin(THREE.MathUtils.degToRad(fov / 2));
    this.camera = new THREE.PerspectiveCamera(fov, 1, 1, distance * 10);
    this.camera.position.set(0.35, 0.6, 0.72).normalize().multiplyScalar(distance);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.target.set(0, stroke * 0.35, 0);
    this.controls.update();
    this.controls.saveState();

    this.scene.add(new THREE.HemisphereLight(0xdde6ff, 0x202020, 1.4));
    const sun = new THREE.DirectionalLight(0xffffff, 2.0);
    sun.position.set(span, span * 2, span * 1.5);
    this.scene.add(sun);

    const plate = new THREE.Mesh(
      new THREE.BoxGeometry(cols * pitch + pitch, 4, rows * pitch + pitch),
      new THREE.MeshStandardMaterial({ color: 0x3a4150, roughness: 0.8 }),
    );
    plate.position.y = -2;
    this.scene.add(plate);

    const body = new THREE.CylinderGeometry(pitch * 0.36, pitch * 0.36, 1, 24);
    body.translate(0, 0.5, 0); // base at y = 0, so that a y-scale is the pin's height
    this.pins = new THREE.InstancedMesh(body, new THREE.MeshStandardMaterial({ roughness: 0.45, metalness: 0.1 }), n);
    this.pins.instanceMatrix.setUsage(THREE.DynamicDrawUsage);
    this.scene.add(this.pins);

    const disc = new THREE.CylinderGeometry(pitch * 0.44, pitch * 0.44, 0.6, 24);
    const ghostMaterial = new THREE.MeshBasicMaterial({ color: 0xbfe3ff, transparent: true, opacity: 0.35, depthWrite: false });
    this.ghost = new THREE.InstancedMesh(disc, ghostMaterial, n);
    this.ghost.instanceMatrix.setUsage(THREE.DynamicDrawUsage);
    this.scene.add(this.ghost);

    // The selected pin's outline: a ring round its top and one round its foot, drawn over the
    // pins so that it shows from any side without hiding the pin's colour.
    this.outline = new THREE.Group();
    for (const y of [0, 1]) {
      // The top ring shows through whatever stands in front; the foot ring only where it is seen.
      const material = new THREE.MeshBasicMaterial({ color: PALETTE.outline, depthTest: y === 0, transparent: true, opacity: 0.95 });
      const ring = new THREE.Mesh(new THREE.TorusGeometry(pitch * 0.43, 0.45, 8, 40), material);
      ring.rotation.x = Math.PI / 2;
      ring.position.y = y;
      ring.name = y ? "top" : "foot";
      ring.renderOrder = 10;
      this.outline.add(ring);
    }
    this.scene.add(this.outline);

    for (let i = 0; i < n; i++) {
      this.placePin(i, 0);
      this.placeGhost(i, null);
      this.pins.setColorAt(i, idleColour);
    }
    this.pins.computeBoundingSphere();
    this.placeOutline();

    const canvas = this.renderer.domElement;
    // Capture phase: a press on a pin is seen before the orbit controls start a rotation.
    canvas.addEventListener("pointerdown", (e) => this.pointerDown(e), { capture: true });
    canvas.addEventListener("pointermove", (e) => this.pointerMove(e));
    canvas.addEventListener("pointerup", (e) => this.pointerUp(e));
    canvas.addEventListener("pointercancel", (e) => this.pointerUp(e));
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
    this.renderer.setAnimationLoop(() => this.renderer.render(this.scene, this.camera));
  }

  /** Number of pins drawn. */
  get count(): number {
    return this.pins.count;
  }

  /** World position of pin `i`'s base. */
  private position(i: number): THREE.Vector3 {
    const { rows, cols, pin_pitch_mm: pitch } = this.device;
    const x = i % cols;
    const y = Math.floor(i / cols);
    return new THREE.Vector3((x - (cols - 1) / 2) * pitch, 0, ((rows - 1) / 2 - y) * pitch);
  }

  private placePin(i: number, heightMm: number): void {
    const p = this.position(i);
    this.heights[i] = heightMm;
    this.matrix.makeScale(1, Math.max(heightMm, 0) + STUB_MM, 1).setPosition(p);
    this.pins.setMatrixAt(i, this.matrix);
  }

  private placeGhost(i: number, targetMm: number | null): void {
    const p = this.position(i);
    if (targetMm === null) {
      this.matrix.makeScale(0, 0, 0); // no target on this pin: nothing drawn
    } else {
      this.matrix.makeTranslation(p.x, targetMm + STUB_MM, p.z);
    }
    this.ghost.setMatrixAt(i, this.matrix);
  }

  /** Show a telemetry frame: heights, the target ghost, the colours and the outline. */
  update(t: Telemetry): void {
    const n = this.count;
    for (let i = 0; i < n; i++) {
      this.placePin(i, t.heights_mm[i]);
      this.placeGhost(i, t.target_mm[i]);
      this.pins.setColorAt(i, pinColour(t, i, this.colourBy, this.device.stroke_mm, this.colour));
    }
    this.placeOutline();
    this.pins.instanceMatrix.needsUpdate = true;
    this.ghost.instanceMatrix.needsUpdate = true;
    if (this.pins.instanceColor) this.pins.instanceColor.needsUpdate = true;
    this.pins.computeBoundingSphere();
  }

  /** Move the outline to the selected pin at its drawn height. */
  placeOutline(): void {
    const p = this.position(this.selected);
    this.outline.position.set(p.x, 0, p.z);
    this.outline.getObjectByName("top")!.position.y = Math.max(this.heights[this.selected], 0) + STUB_MM;
    this.outline.getObjectByName("foot")!.position.y = 0.2;
  }

  /** The pin the outline is drawn round (for tests). */
  outlinedPin(): number {
    const { rows, cols, pin_pitch_mm: pitch } = this.device;
    const x = Math.round(this.outline.position.x / pitch + (cols - 1) / 2);
    const y = Math.round((rows - 1) / 2 - this.outline.position.z / pitch);
    return x + cols * y;
  }

  /** The camera's position and the point it looks at, mm (for tests). */
  cameraView(): number[] {
    return [...this.camera.position.toArray(), ...this.controls.target.toArray()];
  }

  /** Back to the starting camera. */
  resetView(): void {
    this.controls.reset();
  }

  /** Rendered pin heights, mm, read back from the instance transforms. */
  renderedHeightsMm(): number[] {
    return instanceTransforms(this.pins).map(({ scale }) => scale.y - STUB_MM);
  }

  /** Drawn ghost heights (the displayed target), mm; null where none is drawn. */
  renderedTargetsMm(): (number | null)[] {
    return instanceTransforms(this.ghost).map(({ position, scale }) => (scale.y === 0 ? null : position.y - STUB_MM));
  }

  /** Drawn pin colours as "#rrggbb". */
  renderedColours(): string[] {
    const c = new THREE.Color();
    return Array.from({ length: this.count }, (_, i) => {
      this.pins.getColorAt(i, c);
      return `#${c.getHexString()}`;
    });
  }

  /** Page coordinates of the top of pin `i` (for pointing at it). */
  pinScreenPosition(i: number): { x: number; y: number } {
    const p = this.position(i);
    p.y = this.heights[i] + STUB_MM * 0.5;
    p.project(this.camera);
    const rect = this.renderer.domElement.getBoundingClientRect();
    return { x: rect.left + ((p.x + 1) / 2) * rect.width, y: rect.top + ((1 - p.y) / 2) * rect.height };
  }

  private pick(e: PointerEvent): number | null {
    const rect = this.renderer.domElement.getBoundingClientRect();
    const ndc = new THREE.Vector2(((e.clientX - rect.left) / rect.width) * 2 - 1, -((e.clientY - rect.top) / rect.height) * 2 + 1);
    this.raycaster.setFromCamera(ndc, this.camera);
    const hit = this.raycaster.intersectObject(this.pins, false)[0];
    return hit?.instanceId ?? null;
  }

  // On a pin, a pointer that lets go within CLICK_SLOP_PX selects the pin; one that goes
  // further down presses it (the press begins there, so a click never presses).
  private pointerDown(e: PointerEvent): void {
    const index = this.pick(e);
    if (index === null) return; // not on a pin: the orbit controls take it
    this.controls.enabled = false;
    this.pointer = { index, startX: e.clientX, startY: e.clientY, id: e.pointerId, dragging: false };
    this.renderer.domElement.setPointerCapture(e.pointerId);
  }

  private pointerMove(e: PointerEvent): void {
    const p = this.pointer;
    if (!p) return;
    if (!p.dragging) {
      if (e.clientY - p.startY < CLICK_SLOP_PX) return;
      p.dragging = true;
      this.events.start(p.index);
    }
    this.events.move(Math.max(0, e.clientY - p.startY));
  }

  private pointerUp(e: PointerEvent): void {
    const p = this.pointer;
    if (!p) return;
    this.pointer = null;
    this.controls.enabled = true;
    if (this.renderer.domElement.hasPointerCapture(e.pointerId)) this.renderer.domElement.releasePointerCapture(e.pointerId);
    if (p.dragging) this.events.end();
    else if (e.type === "pointerup") this.events.select(p.index);
  }

  private resize(): void {
    const { clientWidth: w, clientHeight: h } = this.container;
    if (w === 0 || h === 0) return;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
  }
}
