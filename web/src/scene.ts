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
const FORCE_FULL_N = 3.0;

const lowColour = new THREE.Color(0x2b4c7e);
const highColour = new THREE.Color(0xf2c14e);
const idleColour = new THREE.Color(0x8a94a6);
const contactColour = new THREE.Color(0xff7a1a);
const hotColour = new THREE.Color(0xd6336c);
const forceColour = new THREE.Color(0xe03131);
const selectedTint = new THREE.Color(0xffffff);

export interface PressEvents {
  /** A drag began on pin `index`. */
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
  private dragging: { index: number; startY: number } | null = null;
  colourBy: ColourBy = "height";
  /** The pin whose details are shown: drawn lighter. */
  selected = 0;

  constructor(private container: HTMLElement, private device: DeviceInfo, private events: PressEvents) {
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

    for (let i = 0; i < n; i++) {
      this.placePin(i, 0);
      this.placeGhost(i, null);
      this.pins.setColorAt(i, idleColour);
    }
    this.pins.computeBoundingSphere();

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

  /** Show a telemetry frame: heights, the target ghost and the colours. */
  update(t: Telemetry): void {
    const n = this.count;
    for (let i = 0; i < n; i++) {
      this.placePin(i, t.heights_mm[i]);
      this.placeGhost(i, t.target_mm[i]);
      const colour = this.pinColour(t, i);
      this.pins.setColorAt(i, i === this.selected ? colour.lerp(selectedTint, 0.35) : colour);
    }
    this.pins.instanceMatrix.needsUpdate = true;
    this.ghost.instanceMatrix.needsUpdate = true;
    if (this.pins.instanceColor) this.pins.instanceColor.needsUpdate = true;
    this.pins.computeBoundingSphere();
  }

  private pinColour(t: Telemetry, i: number): THREE.Color {
    switch (this.colourBy) {
      case "height":
        return this.colour.lerpColors(lowColour, highColour, Math.min(Math.max(t.heights_mm[i] / this.device.stroke_mm, 0), 1));
      case "force": {
        const f = t.true_force_n ? t.true_force_n[i] : t.force_n[i];
        return this.colour.lerpColors(idleColour, forceColour, Math.min(Math.max(f / FORCE_FULL_N, 0), 1));
      }
      case "contact":
        return this.colour.copy(t.contact[i] ? contactColour : idleColour);
      case "hot":
        return this.colour.copy(t.hot_area[i] ? hotColour : idleColour);
    }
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

  private pointerDown(e: PointerEvent): void {
    const index = this.pick(e);
    if (index === null) return; // not on a pin: the orbit controls take it
    this.controls.enabled = false;
    this.dragging = { index, startY: e.clientY };
    this.renderer.domElement.setPointerCapture(e.pointerId);
    this.events.start(index);
  }

  private pointerMove(e: PointerEvent): void {
    if (this.dragging) this.events.move(Math.max(0, e.clientY - this.dragging.startY));
  }

  private pointerUp(e: PointerEvent): void {
    if (!this.dragging) return;
    this.dragging = null;
    this.controls.enabled = true;
    if (this.renderer.domElement.hasPointerCapture(e.pointerId)) this.renderer.domElement.releasePointerCapture(e.pointerId);
    this.events.end();
  }

  private resize(): void {
    const { clientWidth: w, clientHeight: h } = this.container;
    if (w === 0 || h === 0) return;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
  }
}
