// The pins in 3D: one instanced mesh for the pins, one for the ghost of the target surface.
// Scene units are millimetres; pin (x, y) stands at X = x·pitch, Z = −y·pitch (row 0 nearest
// the viewer), heights go up +Y.
//
// Sized for 100×100 pins: a frame writes only the instance values that changed (a pin's height
// is one number of its matrix, its colour three) straight into the instance buffers, uploads
// only the range that changed, allocates nothing, and draws the pins in one call; large arrays
// draw square columns (10 triangles a pin); a frame is rendered only when something changed;
// a pin is picked by intersecting the pointer's ray with the pins' cells directly, not through
// the meshes' triangles.

import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import type { DeviceInfo, PinArrays } from "./api";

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
export function pinColour(t: PinArrays, i: number, by: ColourBy, strokeMm: number, out = new THREE.Color()): THREE.Color {
  switch (by) {
    case "height":
      return out.lerpColors(lowColour, highColour, Math.min(Math.max(t.heights_mm[i] / strokeMm, 0), 1) || 0);
    case "force": {
      const f = t.true_force_n ? t.true_force_n[i] : t.force_n[i];
      return out.lerpColors(idleColour, forceColour, Math.min(Math.max(f / FORCE_FULL_N, 0), 1) || 0);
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

/** Arrays above this many pins draw a pin as a square column and its target as a square (a few
 * pixels wide either way): 10 and 2 triangles instead of a cylinder's 96 and a disc's. */
const LARGE_ARRAY_PINS = 2500;

/** A pin's body, base at y = 0 and 1 mm tall (a y-scale is the pin's height), `width` mm across:
 * a cylinder, or on large arrays a square column without the bottom face no one sees. */
function pinGeometry(width: number, pins: number): THREE.BufferGeometry {
  if (pins <= LARGE_ARRAY_PINS) return new THREE.CylinderGeometry(width / 2, width / 2, 1, pins > 400 ? 12 : 24).translate(0, 0.5, 0);
  const box = new THREE.BoxGeometry(width, 1, width).translate(0, 0.5, 0);
  const index = Array.from(box.index!.array);
  box.setIndex([...index.slice(0, 18), ...index.slice(24)]); // faces +x, −x, +y, (−y dropped), +z, −z
  box.clearGroups();
  return box;
}

/** The target's mark, `width` mm across, its top 0.3 mm over the target: a disc, or on large
 * arrays a square. */
function ghostGeometry(width: number, pins: number): THREE.BufferGeometry {
  if (pins <= LARGE_ARRAY_PINS) return new THREE.CylinderGeometry(width / 2, width / 2, 0.6, pins > 400 ? 12 : 24);
  return new THREE.PlaneGeometry(width, width).rotateX(-Math.PI / 2).translate(0, 0.3, 0);
}

/** The changed span of an instance attribute within one frame, uploaded alone. */
class DirtyRange {
  lo = Infinity;
  hi = -1;

  mark(i: number): void {
    if (i < this.lo) this.lo = i;
    if (i > this.hi) this.hi = i;
  }

  /** Queue the changed items (`itemSize` numbers each) of `attribute` for upload, and start
   * over; whether anything changed. */
  flush(attribute: THREE.BufferAttribute, itemSize: number): boolean {
    if (this.hi < 0) return false;
    attribute.clearUpdateRanges();
    attribute.addUpdateRange(this.lo * itemSize, (this.hi - this.lo + 1) * itemSize);
    attribute.needsUpdate = true;
    this.lo = Infinity;
    this.hi = -1;
    return true;
  }
}

export class PinScene {
  readonly renderer: THREE.WebGLRenderer;
  private scene = new THREE.Scene();
  private camera: THREE.PerspectiveCamera;
  private controls: OrbitControls;
  private pins: THREE.InstancedMesh;
  private ghost: THREE.InstancedMesh;
  /** Drawn heights, mm (what each pin's matrix holds, less the stub). */
  private heights: Float64Array;
  /** Each pin's base, mm. */
  private baseX: Float32Array;
  private baseZ: Float32Array;
  private pinMatrices: Float32Array;
  private ghostMatrices: Float32Array;
  private pinColours: Float32Array;
  private pinsDirty = new DirtyRange();
  private ghostDirty = new DirtyRange();
  private coloursDirty = new DirtyRange();
  private matrix = new THREE.Matrix4();
  private colour = new THREE.Color();
  private raycaster = new THREE.Raycaster();
  private ndc = new THREE.Vector2();
  private outline: THREE.Group;
  private pointer: { index: number; startX: number; startY: number; id: number; dragging: boolean } | null = null;
  /** Frames rendered, and the time spent in the renderer's calls, ms. */
  private rendered = { frames: 0, ms: 0 };
  /** Whether the next animation frame renders. */
  private needsRender = true;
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

    this.pins = new THREE.InstancedMesh(pinGeometry(pitch * 0.72, n),
                                        new THREE.MeshStandardMaterial({ roughness: 0.45, metalness: 0.1 }), n);
    this.pins.instanceMatrix.setUsage(THREE.DynamicDrawUsage);
    this.scene.add(this.pins);

    const ghostMaterial = new THREE.MeshBasicMaterial({ color: 0xbfe3ff, transparent: true, opacity: 0.35, depthWrite: false });
    this.ghost = new THREE.InstancedMesh(ghostGeometry(pitch * 0.88, n), ghostMaterial, n);
    this.ghost.instanceMatrix.setUsage(THREE.DynamicDrawUsage);
    this.ghost.visible = false; // until a pin has a target
    this.scene.add(this.ghost);

    // The selected pin's outline: a ring round its top and one round its foot, drawn over the
    // pins so that it shows from any side without hiding the pin's colour.
    this.outline = new THREE.Group();
    for (const y of [0, 1]) {
      // The top ring shows through whatever stands in front; the foot ring only where it is seen.
      const material = new THREE.MeshBasicMaterial({ color: PALETTE.outline, depthTest: y === 0, transparent: true, opacity: 0.95 });
      // A tube of a pixel or two at the starting distance, however large the array.
      const ring = new THREE.Mesh(new THREE.TorusGeometry(pitch * 0.43, Math.max(0.45, span / 400), 8, 40), material);
      ring.rotation.x = Math.PI / 2;
      ring.position.y = y;
      ring.name = y ? "top" : "foot";
      ring.renderOrder = 10;
      this.outline.add(ring);
    }
    this.scene.add(this.outline);

    // Every instance starts at the bottom stop without a target; later frames change single numbers.
    this.baseX = new Float32Array(n);
    this.baseZ = new Float32Array(n);
    for (let i = 0; i < n; i++) {
      const x = i % cols, y = Math.floor(i / cols);
      this.baseX[i] = (x - (cols - 1) / 2) * pitch;
      this.baseZ[i] = ((rows - 1) / 2 - y) * pitch;
      this.matrix.makeScale(1, STUB_MM, 1).setPosition(this.baseX[i], 0, this.baseZ[i]);
      this.pins.setMatrixAt(i, this.matrix);
      this.matrix.makeScale(0, 0, 0).setPosition(this.baseX[i], STUB_MM, this.baseZ[i]); // no target: nothing drawn
      this.ghost.setMatrixAt(i, this.matrix);
      this.pins.setColorAt(i, idleColour);
    }
    this.pinMatrices = this.pins.instanceMatrix.array as Float32Array;
    this.ghostMatrices = this.ghost.instanceMatrix.array as Float32Array;
    this.pinColours = this.pins.instanceColor!.array as Float32Array;
    this.pins.instanceColor!.setUsage(THREE.DynamicDrawUsage);
    // Fixed bounds: the array at full stroke (recomputing them would walk every instance each frame).
    const bounds = new THREE.Sphere(new THREE.Vector3(0, (stroke + STUB_MM) / 2, 0), radius + pitch);
    this.pins.boundingSphere = bounds;
    this.ghost.boundingSphere = bounds.clone();
    this.placeOutline();

    const canvas = this.renderer.domElement;
    // Capture phase: a press on a pin is seen before the orbit controls start a rotation.
    canvas.addEventListener("pointerdown", (e) => this.pointerDown(e), { capture: true });
    canvas.addEventListener("pointermove", (e) => this.pointerMove(e));
    canvas.addEventListener("pointerup", (e) => this.pointerUp(e));
    canvas.addEventListener("pointercancel", (e) => this.pointerUp(e));
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
    // A frame is rendered when something in it changed (a telemetry frame that moved or
    // recoloured a pin, the camera, the selection, the size), at most once per animation frame.
    this.controls.addEventListener("change", () => (this.needsRender = true));
    this.renderer.setAnimationLoop(() => {
      if (!this.needsRender) return;
      this.needsRender = false;
      const start = performance.now();
      this.renderer.render(this.scene, this.camera);
      this.rendered.frames += 1;
      this.rendered.ms += performance.now() - start;
    });
  }

  /** Frames rendered so far, the time spent issuing them, ms, and the draw calls of the last
   * frame (for tests and measurements). */
  renderStats(): { frames: number; ms: number; calls: number } {
    return { ...this.rendered, calls: this.renderer.info.render.calls };
  }

  /** Render the next animation frame even if nothing changed (for measurements: a frame in which
   * every pin moved costs the same). */
  invalidate(): void {
    this.needsRender = true;
  }

  /** Number of pins drawn. */
  get count(): number {
    return this.pins.count;
  }

  /** Show a telemetry frame: heights, the target ghost, the colours and the outline. Only
   * what changed is written and uploaded. */
  update(t: PinArrays): void {
    const n = this.count;
    const stroke = this.device.stroke_mm;
    const pins = this.pinMatrices, ghost = this.ghostMatrices, colours = this.pinColours;
    for (let i = 0; i < n; i++) {
      const h = t.heights_mm[i];
      const drawn = Number.isFinite(h) ? Math.max(h, 0) : 0;
      if (drawn !== this.heights[i]) {
        this.heights[i] = drawn;
        pins[16 * i + 5] = drawn + STUB_MM; // the y scale
        this.pinsDirty.mark(i);
      }
      const target = t.target_mm[i];
      const shown = Number.isFinite(target) ? 1 : 0; // no target on this pin: a disc of no size
      const y = shown ? target + STUB_MM : STUB_MM;
      const g = 16 * i;
      if (ghost[g] !== shown || ghost[g + 13] !== Math.fround(y)) {
        ghost[g] = ghost[g + 5] = ghost[g + 10] = shown;
        ghost[g + 13] = y;
        this.ghostDirty.mark(i);
      }
      const c = pinColour(t, i, this.colourBy, stroke, this.colour);
      const k = 3 * i;
      if (colours[k] !== Math.fround(c.r) || colours[k + 1] !== Math.fround(c.g) || colours[k + 2] !== Math.fround(c.b)) {
        colours[k] = c.r;
        colours[k + 1] = c.g;
        colours[k + 2] = c.b;
        this.coloursDirty.mark(i);
      }
    }
    // Without any target the ghost is not drawn at all (its instances would still cost vertices).
    let anyTarget = false;
    for (let i = 0; i < n && !anyTarget; i++) anyTarget = ghost[16 * i] !== 0;
    if (this.ghost.visible !== anyTarget) {
      this.ghost.visible = anyTarget;
      this.needsRender = true;
    }
    this.needsRender ||= this.pinsDirty.flush(this.pins.instanceMatrix, 16);
    this.needsRender ||= this.ghostDirty.flush(this.ghost.instanceMatrix, 16);
    this.needsRender ||= this.coloursDirty.flush(this.pins.instanceColor!, 3);
    this.placeOutline();
  }

  /** Move the outline to the selected pin at its drawn height. */
  placeOutline(): void {
    const i = this.selected;
    const top = this.outline.getObjectByName("top")!;
    const y = this.heights[i] + STUB_MM;
    if (this.outline.position.x === this.baseX[i] && this.outline.position.z === this.baseZ[i] && top.position.y === y) return;
    this.outline.position.set(this.baseX[i], 0, this.baseZ[i]);
    top.position.y = y;
    this.outline.getObjectByName("foot")!.position.y = 0.2;
    this.needsRender = true;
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
    this.needsRender = true;
  }

  /** Rendered pin heights, mm, read back from the instance matrices. */
  renderedHeightsMm(): number[] {
    return Array.from({ length: this.count }, (_, i) => this.pinMatrices[16 * i + 5] - STUB_MM);
  }

  /** Drawn ghost heights (the displayed target), mm; null where none is drawn. */
  renderedTargetsMm(): (number | null)[] {
    const m = this.ghostMatrices;
    return Array.from({ length: this.count }, (_, i) => (m[16 * i + 5] === 0 ? null : m[16 * i + 13] - STUB_MM));
  }

  /** Drawn pin colours as "#rrggbb". */
  renderedColours(): string[] {
    return Array.from({ length: this.count }, (_, i) => `#${this.colour.fromArray(this.pinColours, 3 * i).getHexString()}`);
  }

  /** Page coordinates of the top of pin `i` (for pointing at it). */
  pinScreenPosition(i: number): { x: number; y: number } {
    const p = new THREE.Vector3(this.baseX[i], this.heights[i] + STUB_MM * 0.5, this.baseZ[i]);
    p.project(this.camera);
    const rect = this.renderer.domElement.getBoundingClientRect();
    return { x: rect.left + ((p.x + 1) / 2) * rect.width, y: rect.top + ((1 - p.y) / 2) * rect.height };
  }

  /** The pin under the pointer: the nearest whose cell-wide cylinder (a pin owns its cell, so
   * there are no gaps to miss on a dense array) the pointer's ray enters, through its side or
   * its top; null if none. O(pins) arithmetic, no triangles. */
  private pick(e: PointerEvent): number | null {
    const rect = this.renderer.domElement.getBoundingClientRect();
    this.ndc.set(((e.clientX - rect.left) / rect.width) * 2 - 1, -((e.clientY - rect.top) / rect.height) * 2 + 1);
    this.raycaster.setFromCamera(this.ndc, this.camera);
    const { origin: o, direction: d } = this.raycaster.ray;
    const r = this.device.pin_pitch_mm * 0.5;
    const a = d.x * d.x + d.z * d.z;
    let best: number | null = null;
    let nearest = Infinity;
    for (let i = 0; i < this.count; i++) {
      const top = this.heights[i] + STUB_MM;
      const ox = o.x - this.baseX[i], oz = o.z - this.baseZ[i];
      const b = d.x * ox + d.z * oz;
      const c = ox * ox + oz * oz - r * r;
      const disc = b * b - a * c;
      if (disc < 0 || a === 0) continue;
      const tSide = (-b - Math.sqrt(disc)) / a; // where the ray enters the infinite cylinder
      let hit = Infinity;
      const ySide = o.y + tSide * d.y;
      if (tSide > 0 && ySide >= 0 && ySide <= top) hit = tSide;
      else if (d.y < 0) {
        const tTop = (top - o.y) / d.y;
        const px = ox + tTop * d.x, pz = oz + tTop * d.z;
        if (tTop > 0 && px * px + pz * pz <= r * r) hit = tTop;
      }
      if (hit < nearest) {
        nearest = hit;
        best = i;
      }
    }
    return best;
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
    this.needsRender = true;
  }
}
