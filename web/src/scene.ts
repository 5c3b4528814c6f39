// The pins in 3D: one mesh for the pins, one for the ghost of the target surface. Small arrays
// draw each pin as an instance of a cylinder; arrays of more than 2,500 pins as one merged
// surface of pin tops, which software WebGL draws several times faster (see `SurfacePins`).
// Scene units are millimetres; pin (x, y) stands at X = x·pitch, Z = −y·pitch (row 0 nearest
// the viewer), heights go up +Y.
//
// Sized for 100×100 pins: a frame writes only the values that changed (a pin's height, its
// colour) straight into the vertex or instance buffers, uploads only the range that changed,
// allocates nothing of its own (three.js keeps a small object per uploaded range), and draws
// the pins in one call; a frame is rendered only when something
// changed; a pin is picked by intersecting the pointer's ray with the pins' cells directly, not
// through the meshes' triangles.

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
  disabled: "#2a2d33",
};

const lowColour = new THREE.Color(PALETTE.low);
const highColour = new THREE.Color(PALETTE.high);
const idleColour = new THREE.Color(PALETTE.idle);
const contactColour = new THREE.Color(PALETTE.contact);
const hotColour = new THREE.Color(PALETTE.hot);
const forceColour = new THREE.Color(PALETTE.force);
const disabledColour = new THREE.Color(PALETTE.disabled);

/** Colour of pin `i` in frame `t` when colouring by `by` (`stroke_mm`: the full-stroke height). */
export function pinColour(t: PinArrays, i: number, by: ColourBy, strokeMm: number, out = new THREE.Color()): THREE.Color {
  // A pin out of service is dark whatever the colouring: none of its signals is to be trusted.
  if (t.disabled?.[i]) return out.copy(disabledColour);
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

/** Arrays up to this many pins can show each pin's number in the 3D view. */
export const PIN_NUMBERS_MAX = 400;

/** Arrays above this many pins are drawn as one merged surface of pin tops (see
 * `SurfacePins`) instead of instanced cylinders. */
const LARGE_ARRAY_PINS = 2500;

/** How the pins and the target's ghost are drawn: what `PinScene` writes into per pin, and reads
 * back for tests. Heights are drawn heights, mm, stub included. */
interface PinBodies {
  /** The meshes to add to the scene. */
  readonly objects: THREE.Mesh[];
  /** Set pin `i`'s drawn height (marked for upload if it changed). */
  setHeight(i: number, mm: number): void;
  /** Set pin `i`'s colour (marked for upload if it changed). */
  setColour(i: number, c: THREE.Color): void;
  /** Set pin `i`'s target mark at `mm`, or none (null) (marked for upload if it changed). */
  setTarget(i: number, mm: number | null): void;
  /** Draw the ghost only while some pin has a target mark (without any, its pins would still
   * cost vertices); whether that changed. */
  showGhostIfAnyTarget(): boolean;
  /** Queue what changed since the last call for upload; whether anything did. */
  flush(): boolean;
  /** Drawn height of pin `i`, mm, stub included. */
  height(i: number): number;
  /** Drawn target of pin `i`, mm, stub included, or null. */
  target(i: number): number | null;
  /** Drawn colour of pin `i`. */
  colour(i: number, out: THREE.Color): THREE.Color;
}

/** Pins as instances of one cylinder, and the target as instances of one disc: the look of a
 * small array, one draw call each (a pin's height is one number of its matrix, its colour three). */
class InstancedPins implements PinBodies {
  readonly objects: THREE.Mesh[];
  private pins: THREE.InstancedMesh;
  private ghost: THREE.InstancedMesh;
  private pinMatrices: Float32Array;
  private ghostMatrices: Float32Array;
  private pinColours: Float32Array;
  private pinsDirty = new DirtyRange();
  private ghostDirty = new DirtyRange();
  private coloursDirty = new DirtyRange();
  /** Pins with a target mark. */
  private targetCount = 0;

  constructor(baseX: Float32Array, baseZ: Float32Array, pitch: number) {
    const n = baseX.length;
    const segments = n > 400 ? 12 : 24;
    const body = new THREE.CylinderGeometry(pitch * 0.36, pitch * 0.36, 1, segments).translate(0, 0.5, 0);
    this.pins = new THREE.InstancedMesh(body, new THREE.MeshStandardMaterial({ roughness: 0.45, metalness: 0.1 }), n);
    this.pins.instanceMatrix.setUsage(THREE.DynamicDrawUsage);
    const disc = new THREE.CylinderGeometry(pitch * 0.44, pitch * 0.44, 0.6, segments);
    this.ghost = new THREE.InstancedMesh(disc, ghostMaterial(false), n);
    this.ghost.instanceMatrix.setUsage(THREE.DynamicDrawUsage);
    this.ghost.visible = false; // until a pin has a target
    const matrix = new THREE.Matrix4();
    for (let i = 0; i < n; i++) {
      this.pins.setMatrixAt(i, matrix.makeScale(1, STUB_MM, 1).setPosition(baseX[i], 0, baseZ[i]));
      this.ghost.setMatrixAt(i, matrix.makeScale(0, 0, 0).setPosition(baseX[i], STUB_MM, baseZ[i])); // no target: nothing drawn
      this.pins.setColorAt(i, idleColour);
    }
    this.pinMatrices = this.pins.instanceMatrix.array as Float32Array;
    this.ghostMatrices = this.ghost.instanceMatrix.array as Float32Array;
    this.pinColours = this.pins.instanceColor!.array as Float32Array;
    this.pins.instanceColor!.setUsage(THREE.DynamicDrawUsage);
    this.objects = [this.pins, this.ghost];
  }

  setHeight(i: number, mm: number): void {
    if (this.pinMatrices[16 * i + 5] === Math.fround(mm)) return;
    this.pinMatrices[16 * i + 5] = mm; // the y scale
    this.pinsDirty.mark(i);
  }

  setColour(i: number, c: THREE.Color): void {
    if (writeColour(this.pinColours, 3 * i, 1, c)) this.coloursDirty.mark(i);
  }

  setTarget(i: number, mm: number | null): void {
    const g = this.ghostMatrices, k = 16 * i;
    const shown = mm === null ? 0 : 1; // no target on this pin: a disc of no size
    const y = mm === null ? STUB_MM : mm;
    if (g[k] === shown && g[k + 13] === Math.fround(y)) return;
    this.targetCount += shown - g[k];
    g[k] = g[k + 5] = g[k + 10] = shown;
    g[k + 13] = y;
    this.ghostDirty.mark(i);
  }

  showGhostIfAnyTarget(): boolean {
    return showIf(this.ghost, this.targetCount > 0);
  }

  flush(): boolean {
    const pins = this.pinsDirty.flush(this.pins.instanceMatrix, 16);
    const ghost = this.ghostDirty.flush(this.ghost.instanceMatrix, 16);
    return this.coloursDirty.flush(this.pins.instanceColor!, 3) || pins || ghost;
  }

  height(i: number): number {
    return this.pinMatrices[16 * i + 5];
  }

  target(i: number): number | null {
    return this.ghostMatrices[16 * i + 5] === 0 ? null : this.ghostMatrices[16 * i + 13];
  }

  colour(i: number, out: THREE.Color): THREE.Color {
    return out.fromArray(this.pinColours, 3 * i);
  }
}

/** Height difference between neighbouring pins, mm, below which no wall is drawn between them:
 * just over two counts of the height sensor (readings come in 0.25 mm steps, so a wall stands
 * where neighbours differ by three counts or more), so that noise of a count either way on a
 * flat surface draws none. What shows through the crack left by a smaller step is the dark line
 * the grid draws there anyway. */
const SURFACE_WALL_MIN_MM = 0.55;

/**
 * Pins of a large array as one merged, flat-shaded mesh: each pin's top is a square filling its
 * cell at its height, a wall joins it to a neighbour at a different height, a skirt joins the
 * array's edge to the plate, and a dark line at each cell's edge (drawn by the fragment shader)
 * shows the pins as a grid where the surface is flat.
 *
 * Why not instances: software WebGL (SwiftShader, what a machine without a GPU renders with)
 * pays for every instance and every triangle drawn, and the columns' sides, which mostly hide
 * each other, were most of them; 10,000 instanced columns drew at 3–4 frames a second on a
 * 2-core machine (docs/performance.md has this surface's figures). One draw call either way.
 * A pin owns four vertices (its top's corners, 3 numbers each): its height is the y of all four,
 * its colour theirs; the walls are an index list rebuilt when heights change.
 */
class SurfacePins implements PinBodies {
  readonly objects: THREE.Mesh[];
  private positions: Float32Array;
  private colours: Float32Array;
  private ghostPositions: Float32Array;
  /** The tops, the skirt, then the walls drawn now (`wallsFrom` on). */
  private index: Uint32Array;
  private wallsFrom: number;
  private surface: THREE.Mesh;
  private ghost: THREE.Mesh;
  private heightsDirty = new DirtyRange();
  private coloursDirty = new DirtyRange();
  private ghostDirty = new DirtyRange();
  /** Each pin's drawn target, mm, stub included; NaN where none. */
  private targets: Float32Array;
  private targetCount = 0;

  constructor(private baseX: Float32Array, private baseZ: Float32Array, private rows: number, private cols: number,
              private pitch: number) {
    const n = rows * cols;
    const half = pitch / 2;
    // Corners 0..3 of a pin: (−x, front), (+x, front), (+x, back), (−x, back); the front is +z.
    const cx = [-half, half, half, -half], cz = [half, half, -half, -half];
    // The skirt's feet: two vertices on the plate for each border edge of the array.
    const feet = 4 * (rows + cols);
    this.positions = new Float32Array(12 * n + 3 * feet);
    this.colours = new Float32Array(12 * n + 3 * feet);
    for (let i = 0; i < n; i++) {
      for (let c = 0; c < 4; c++) {
        this.positions.set([baseX[i] + cx[c], STUB_MM, baseZ[i] + cz[c]], 12 * i + 3 * c);
        idleColour.toArray(this.colours, 12 * i + 3 * c);
      }
    }
    // At most: a top per pin, a skirt quad per border edge, a wall per pair of neighbours.
    this.index = new Uint32Array(6 * n + 6 * (feet / 2) + 6 * (2 * n - rows - cols));
    let end = 0;
    const quad = (a: number, b: number, c: number, d: number) => (end = this.writeQuad(end, a, b, c, d));
    for (let i = 0; i < n; i++) quad(4 * i, 4 * i + 1, 4 * i + 2, 4 * i + 3);
    // The skirt: each border pin's outer edge down to feet of its own on the plate.
    let foot = 4 * n;
    const skirt = (top0: number, top1: number) => {
      for (const t of [top0, top1]) {
        this.positions.set([this.positions[3 * t], 0, this.positions[3 * t + 2]], 3 * foot);
        skirtColour.toArray(this.colours, 3 * foot);
        foot += 1;
      }
      quad(top0, top1, foot - 1, foot - 2);
    };
    const corner = (x: number, y: number, c: number) => 4 * (x + cols * y) + c;
    for (let x = 0; x < cols; x++) {
      skirt(corner(x, 0, 0), corner(x, 0, 1));
      skirt(corner(x, rows - 1, 2), corner(x, rows - 1, 3));
    }
    for (let y = 0; y < rows; y++) {
      skirt(corner(0, y, 3), corner(0, y, 0));
      skirt(corner(cols - 1, y, 1), corner(cols - 1, y, 2));
    }
    this.wallsFrom = end;
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute("position", new THREE.BufferAttribute(this.positions, 3).setUsage(THREE.DynamicDrawUsage));
    geometry.setAttribute("color", new THREE.BufferAttribute(this.colours, 3).setUsage(THREE.DynamicDrawUsage));
    geometry.setIndex(new THREE.BufferAttribute(this.index, 1).setUsage(THREE.DynamicDrawUsage));
    geometry.setDrawRange(0, end);
    this.surface = new THREE.Mesh(geometry, surfaceMaterial(baseX[0], baseZ[0], pitch));

    // The target: a square over each pin that has one, collapsed to a point on a pin without.
    this.targets = new Float32Array(n).fill(NaN);
    this.ghostPositions = new Float32Array(12 * n);
    const ghostIndex = new Uint32Array(6 * n);
    for (let i = 0; i < n; i++) {
      this.placeTarget(i, STUB_MM, 0);
      ghostIndex.set([4 * i, 4 * i + 1, 4 * i + 2, 4 * i, 4 * i + 2, 4 * i + 3], 6 * i);
    }
    const ghostGeometry = new THREE.BufferGeometry();
    ghostGeometry.setAttribute("position", new THREE.BufferAttribute(this.ghostPositions, 3).setUsage(THREE.DynamicDrawUsage));
    ghostGeometry.setIndex(new THREE.BufferAttribute(ghostIndex, 1));
    this.ghost = new THREE.Mesh(ghostGeometry, ghostMaterial(true));
    this.ghost.visible = false; // until a pin has a target
    this.objects = [this.surface, this.ghost];
  }

  /** Place pin `i`'s target square at height `y`, mm, `half` mm either way of its centre (0: none drawn). */
  private placeTarget(i: number, y: number, half: number): void {
    const g = this.ghostPositions, x = this.baseX[i], z = this.baseZ[i];
    for (let c = 0; c < 4; c++) {
      const k = 12 * i + 3 * c;
      g[k] = x + (c === 0 || c === 3 ? -half : half);
      g[k + 1] = y;
      g[k + 2] = z + (c < 2 ? half : -half);
    }
  }

  /** List a wall between every two neighbours whose heights differ by `SURFACE_WALL_MIN_MM` or
   * more, after the tops and the skirt; the new end of the index list. */
  private listWalls(): number {
    const { rows, cols, positions: p } = this;
    let end = this.wallsFrom;
    for (let y = 0; y < rows; y++) {
      for (let x = 0; x < cols; x++) {
        const i = x + cols * y, h = p[12 * i + 1];
        // To the right: this pin's corners 1, 2 and the next one's 0, 3 stand on one line.
        if (x + 1 < cols && Math.abs(p[12 * (i + 1) + 1] - h) >= SURFACE_WALL_MIN_MM) {
          end = this.writeQuad(end, 4 * i + 1, 4 * (i + 1), 4 * (i + 1) + 3, 4 * i + 2);
        }
        // Behind: this pin's corners 3, 2 and the one behind's 0, 1.
        if (y + 1 < rows && Math.abs(p[12 * (i + cols) + 1] - h) >= SURFACE_WALL_MIN_MM) {
          end = this.writeQuad(end, 4 * i + 3, 4 * i + 2, 4 * (i + cols) + 1, 4 * (i + cols));
        }
      }
    }
    return end;
  }

  /** Write the quad a–b–c–d (two triangles) into the index list at `at`; the end after it. */
  private writeQuad(at: number, a: number, b: number, c: number, d: number): number {
    const index = this.index;
    index[at] = a; index[at + 1] = b; index[at + 2] = c;
    index[at + 3] = a; index[at + 4] = c; index[at + 5] = d;
    return at + 6;
  }

  setHeight(i: number, mm: number): void {
    const p = this.positions, k = 12 * i + 1;
    if (p[k] === Math.fround(mm)) return;
    p[k] = p[k + 3] = p[k + 6] = p[k + 9] = mm;
    this.heightsDirty.mark(i);
  }

  setColour(i: number, c: THREE.Color): void {
    if (writeColour(this.colours, 12 * i, 4, c)) this.coloursDirty.mark(i);
  }

  setTarget(i: number, mm: number | null): void {
    const was = this.targets[i];
    if (mm === null ? Number.isNaN(was) : was === Math.fround(mm)) return;
    this.targetCount += (mm === null ? 0 : 1) - (Number.isNaN(was) ? 0 : 1);
    this.targets[i] = mm ?? NaN;
    // Just over a pin that reached it, a little narrower than the pin's top.
    if (mm === null) this.placeTarget(i, STUB_MM, 0);
    else this.placeTarget(i, mm + 0.3, (this.pitch * 0.8) / 2);
    this.ghostDirty.mark(i);
  }

  showGhostIfAnyTarget(): boolean {
    return showIf(this.ghost, this.targetCount > 0);
  }

  flush(): boolean {
    const geometry = this.surface.geometry;
    const heights = this.heightsDirty.flush(geometry.getAttribute("position") as THREE.BufferAttribute, 12);
    if (heights) {
      const end = this.listWalls();
      // Only a non-empty wall list is uploaded (a range of length 0 would upload the whole rest).
      if (end > this.wallsFrom) {
        const index = geometry.getIndex()!;
        index.clearUpdateRanges();
        index.addUpdateRange(this.wallsFrom, end - this.wallsFrom);
        index.needsUpdate = true;
      }
      geometry.setDrawRange(0, end);
    }
    const colours = this.coloursDirty.flush(geometry.getAttribute("color") as THREE.BufferAttribute, 12);
    const ghost = this.ghostDirty.flush(this.ghost.geometry.getAttribute("position") as THREE.BufferAttribute, 12);
    return heights || colours || ghost;
  }

  height(i: number): number {
    return this.positions[12 * i + 1];
  }

  target(i: number): number | null {
    return Number.isNaN(this.targets[i]) ? null : this.targets[i];
  }

  colour(i: number, out: THREE.Color): THREE.Color {
    return out.fromArray(this.colours, 12 * i);
  }
}

/** The scene's lights, shared by the small arrays' standard materials (as scene lights) and the
 * large array's own shader (as uniforms). */
const LIGHTS = {
  sky: new THREE.Color(0xdde6ff),
  ground: new THREE.Color(0x202020),
  hemisphere: 1.4,
  sun: new THREE.Color(0xffffff),
  sunIntensity: 2.0,
  /** Towards the sun, per unit of the array's span (the sun moves with the array's size). */
  sunFrom: new THREE.Vector3(1, 2, 1.5),
};

/**
 * The large array's material: diffuse light from the scene's sky, ground and sun on the pins'
 * vertex colours, as a Lambert material would give, with two things a stock material does not do
 * cheaply: the normal of each fragment is its triangle's (from screen-space derivatives, so the
 * corners shared by tops and walls need no normals, and a wall is lit whichever of its two pins
 * is the higher), and a dark rim round each pin's cell draws the pins as a grid. The walls and
 * the skirt lie on cells' edges, so the rim darkens them too, like the sides of a crevice. It
 * costs what three.js's Lambert material with the same lights does (measured: no difference).
 */
function surfaceMaterial(originX: number, originZ: number, pitch: number): THREE.ShaderMaterial {
  return new THREE.ShaderMaterial({
    vertexColors: true,
    side: THREE.DoubleSide,
    uniforms: {
      cellOrigin: { value: new THREE.Vector2(originX, originZ) },
      cellPitch: { value: pitch },
      sky: { value: LIGHTS.sky.clone().multiplyScalar(LIGHTS.hemisphere) },
      ground: { value: LIGHTS.ground.clone().multiplyScalar(LIGHTS.hemisphere) },
      sun: { value: LIGHTS.sun.clone().multiplyScalar(LIGHTS.sunIntensity) },
      sunFrom: { value: LIGHTS.sunFrom.clone().normalize() },
    },
    vertexShader: `
      uniform vec2 cellOrigin;
      uniform float cellPitch;
      varying vec3 vColour;
      varying vec3 vWorld;
      varying vec2 vCell;
      void main() {
        vColour = color;
        vWorld = position; // the surface stands at the scene's origin
        vCell = (position.xz - cellOrigin) / cellPitch;
        gl_Position = projectionMatrix * modelViewMatrix * vec4(position, 1.0);
      }`,
    fragmentShader: `
      uniform vec3 sky;
      uniform vec3 ground;
      uniform vec3 sun;
      uniform vec3 sunFrom;
      varying vec3 vColour;
      varying vec3 vWorld;
      varying vec2 vCell;
      void main() {
        vec3 normal = normalize(cross(dFdx(vWorld), dFdy(vWorld)));
        if (dot(normal, cameraPosition - vWorld) < 0.0) normal = -normal;
        vec3 light = mix(ground, sky, 0.5 * normal.y + 0.5) + sun * max(dot(normal, sunFrom), 0.0);
        vec2 fromCentre = abs(vCell - floor(vCell + 0.5)) * 2.0; // 0 at a pin's centre, 1 at its cell's edge
        float rim = smoothstep(0.72, 0.84, max(fromCentre.x, fromCentre.y));
        gl_FragColor = vec4(vColour * light * (1.0 - 0.45 * rim) / 3.14159265, 1.0);
        #include <colorspace_fragment>
      }`,
  });
}

/** The plate-coloured skirt round a large array. */
const skirtColour = new THREE.Color(0x3a4150);

/** The refresh's tolerance, mm (the device file's `refresh_tolerance_m`): a pin of a large
 * array this close to its target has no ghost drawn. */
export const REFRESH_TOLERANCE_MM = 0.5;

/** The target's see-through material (`bothSides`: for the flat squares of a large array). */
function ghostMaterial(bothSides: boolean): THREE.Material {
  return new THREE.MeshBasicMaterial({ color: 0xbfe3ff, transparent: true, opacity: 0.35, depthWrite: false,
                                       side: bothSides ? THREE.DoubleSide : THREE.FrontSide });
}

/** Make `object` visible or not; whether that changed. */
function showIf(object: THREE.Object3D, visible: boolean): boolean {
  if (object.visible === visible) return false;
  object.visible = visible;
  return true;
}

/** Write `c` into `count` consecutive RGB triples of `colours` from `offset`; whether it changed. */
function writeColour(colours: Float32Array, offset: number, count: number, c: THREE.Color): boolean {
  if (colours[offset] === Math.fround(c.r) && colours[offset + 1] === Math.fround(c.g) && colours[offset + 2] === Math.fround(c.b)) return false;
  for (let k = 0; k < count; k++) c.toArray(colours, offset + 3 * k);
  return true;
}

/** The changed span of an instance or vertex attribute within one frame, uploaded alone. */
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
  private bodies: PinBodies;
  /** Drawn heights, mm (what each pin's body shows, less the stub). */
  private heights: Float64Array;
  /** Each pin's base, mm. */
  private baseX: Float32Array;
  private baseZ: Float32Array;
  private colour = new THREE.Color();
  private raycaster = new THREE.Raycaster();
  private ndc = new THREE.Vector2();
  private outline: THREE.Group;
  private pointer: { index: number; startX: number; startY: number; id: number; dragging: boolean } | null = null;
  /** Frames rendered, and the time spent in the renderer's calls, ms. */
  private rendered = { frames: 0, ms: 0 };
  /** Whether the next animation frame renders. */
  private needsRender = true;
  /** Whether the target's ghost is drawn only over pins away from it (a large array). */
  private ghostOffTargetOnly: boolean;
  colourBy: ColourBy = "height";
  /** The pin whose details are shown: outlined, in its own colour. */
  selected = 0;
  /** Each pin's "(x, y)" over its top, while shown ({@link showPinNumbers}). */
  private numbers: HTMLElement | null = null;

  constructor(private container: HTMLElement, private device: DeviceInfo, private events: PinEvents) {
    const { rows, cols, pin_pitch_mm: pitch, stroke_mm: stroke } = device;
    const n = rows * cols;
    this.heights = new Float64Array(n);
    // Multisampling costs software WebGL about half its frame rate on a large array, whose pins
    // are a few pixels wide anyway (the grid's dark rims soften their edges).
    this.renderer = new THREE.WebGLRenderer({ antialias: n <= LARGE_ARRAY_PINS, preserveDrawingBuffer: true });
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
    // The camera stays above the plate: from below there is nothing but its underside.
    this.controls.maxPolarAngle = THREE.MathUtils.degToRad(85);
    this.controls.target.set(0, stroke * 0.35, 0);
    this.controls.update();
    this.controls.saveState();

    this.scene.add(new THREE.HemisphereLight(LIGHTS.sky, LIGHTS.ground, LIGHTS.hemisphere));
    const sun = new THREE.DirectionalLight(LIGHTS.sun, LIGHTS.sunIntensity);
    sun.position.copy(LIGHTS.sunFrom).multiplyScalar(span);
    this.scene.add(sun);

    const plate = new THREE.Mesh(
      new THREE.BoxGeometry(cols * pitch + pitch, 4, rows * pitch + pitch),
      new THREE.MeshStandardMaterial({ color: 0x3a4150, roughness: 0.8 }),
    );
    plate.position.y = -2;
    this.scene.add(plate);

    // The selected pin's outline: a ring round its top and one round its foot, drawn over the
    // pins so that it shows from any side without hiding the pin's colour.
    this.outline = new THREE.Group();
    for (const y of [0, 1]) {
      // The top ring shows through whatever stands in front; the foot ring only where it is seen.
      const material = new THREE.MeshBasicMaterial({ color: PALETTE.outline, depthTest: y === 0, transparent: true, opacity: 0.95 });
      // A tube of a pixel or two at the starting distance, however large the array; round a
      // pin of a large array the ring is wider than the pin (a sixtieth of the array), or it
      // would be a dot a few pixels across.
      const ring = new THREE.Mesh(new THREE.TorusGeometry(Math.max(pitch * 0.43, span / 60), Math.max(0.45, span / 400), 8, 40),
                                  material);
      ring.rotation.x = Math.PI / 2;
      ring.position.y = y;
      ring.name = y ? "top" : "foot";
      ring.renderOrder = 10;
      this.outline.add(ring);
    }
    this.scene.add(this.outline);

    // Every pin starts at the bottom stop without a target; later frames change single numbers.
    this.baseX = new Float32Array(n);
    this.baseZ = new Float32Array(n);
    for (let i = 0; i < n; i++) {
      const x = i % cols, y = Math.floor(i / cols);
      this.baseX[i] = (x - (cols - 1) / 2) * pitch;
      this.baseZ[i] = ((rows - 1) / 2 - y) * pitch;
    }
    this.bodies = n > LARGE_ARRAY_PINS ? new SurfacePins(this.baseX, this.baseZ, rows, cols, pitch)
                                        : new InstancedPins(this.baseX, this.baseZ, pitch);
    this.ghostOffTargetOnly = n > LARGE_ARRAY_PINS;
    // Fixed bounds: the array at full stroke (recomputing them would walk every pin each frame).
    const bounds = new THREE.Sphere(new THREE.Vector3(0, (stroke + STUB_MM) / 2, 0), radius + pitch);
    for (const body of this.bodies.objects) {
      body.geometry.boundingSphere = bounds;
      if (body instanceof THREE.InstancedMesh) body.boundingSphere = bounds;
      this.scene.add(body);
    }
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
      this.placeNumbers();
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

  /** Show each pin's "(x, y)" over its top (arrays of up to {@link PIN_NUMBERS_MAX} pins:
   * beyond, they would cover the view), or hide them. Returns whether they are shown. */
  showPinNumbers(on: boolean): boolean {
    if (on && !this.numbers && this.count <= PIN_NUMBERS_MAX) {
      const layer = document.createElement("div");
      layer.className = "pin-numbers";
      const cols = this.device.cols;
      for (let i = 0; i < this.count; i++) {
        const label = document.createElement("span");
        label.textContent = `${i % cols}, ${Math.floor(i / cols)}`;
        layer.append(label);
      }
      this.container.append(layer);
      this.numbers = layer;
    } else if (!on && this.numbers) {
      this.numbers.remove();
      this.numbers = null;
    }
    this.needsRender = true;
    return this.numbers !== null;
  }

  /** Put each pin number over its pin's top as the camera sees it now. */
  private placeNumbers(): void {
    if (!this.numbers) return;
    const canvas = this.renderer.domElement.getBoundingClientRect();
    const box = this.container.getBoundingClientRect();
    const labels = this.numbers.children;
    const p = new THREE.Vector3();
    const eye = this.camera.position;
    const towards = new THREE.Vector3();
    // A pin whose top another pin hides from the camera has its number dimmed and put behind
    // the visible ones' (the labels are drawn over the canvas, so nothing hides them).
    const body = this.device.pin_pitch_mm * 0.36;
    for (let i = 0; i < labels.length; i++) {
      p.set(this.baseX[i], this.heights[i] + STUB_MM, this.baseZ[i]);
      towards.subVectors(p, eye);
      const distance = towards.length();
      const hit = this.firstPinAlong(eye, towards.divideScalar(distance), body);
      const hidden = hit.index !== null && hit.index !== i && hit.at < distance - 0.5;
      p.project(this.camera);
      const x = canvas.left - box.left + ((p.x + 1) / 2) * canvas.width;
      const y = canvas.top - box.top + ((1 - p.y) / 2) * canvas.height;
      const label = labels[i] as HTMLElement;
      label.style.transform = `translate(${x.toFixed(1)}px, ${y.toFixed(1)}px) translate(-50%, -130%)`;
      label.classList.toggle("behind", hidden);
    }
  }

  /** The pin numbers shown and where, page coordinates of each label's centre, and whether
   * its pin's top is hidden behind another pin (for tests). */
  pinNumbers(): { text: string; x: number; y: number; behind: boolean }[] {
    if (!this.numbers) return [];
    return Array.from(this.numbers.children, (el) => {
      const r = el.getBoundingClientRect();
      return { text: el.textContent ?? "", x: r.left + r.width / 2, y: r.top + r.height / 2,
               behind: el.classList.contains("behind") };
    });
  }

  /** Number of pins drawn. */
  get count(): number {
    return this.heights.length;
  }

  /** Show a telemetry frame: heights, the target ghost, the colours and the outline. Only
   * what changed is written and uploaded. */
  update(t: PinArrays): void {
    const n = this.count;
    const stroke = this.device.stroke_mm;
    const bodies = this.bodies;
    for (let i = 0; i < n; i++) {
      const h = t.heights_mm[i];
      const drawn = Number.isFinite(h) ? Math.max(h, 0) : 0;
      this.heights[i] = drawn;
      bodies.setHeight(i, drawn + STUB_MM);
      // A large array's ghost marks only the pins away from their target (by more than the
      // refresh's tolerance): over 10,000 pins that reached it, it would only pale the view.
      const target = t.target_mm[i];
      const marked = Number.isFinite(target) && (!this.ghostOffTargetOnly || Math.abs(drawn - target) > REFRESH_TOLERANCE_MM);
      bodies.setTarget(i, marked ? target + STUB_MM : null);
      bodies.setColour(i, pinColour(t, i, this.colourBy, stroke, this.colour));
    }
    // Flushed every frame: what changed is uploaded even when a render is already due.
    const shown = bodies.showGhostIfAnyTarget();
    const changed = bodies.flush();
    this.needsRender ||= shown || changed;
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

  /** Rendered pin heights, mm, read back from what is drawn. */
  renderedHeightsMm(): number[] {
    return Array.from({ length: this.count }, (_, i) => this.bodies.height(i) - STUB_MM);
  }

  /** Drawn ghost heights (the displayed target), mm; null where none is drawn. */
  renderedTargetsMm(): (number | null)[] {
    return Array.from({ length: this.count }, (_, i) => {
      const y = this.bodies.target(i);
      return y === null ? null : y - STUB_MM;
    });
  }

  /** Drawn pin colours as "#rrggbb". */
  renderedColours(): string[] {
    return Array.from({ length: this.count }, (_, i) => `#${this.bodies.colour(i, this.colour).getHexString()}`);
  }

  /** Page coordinates of the top of pin `i` (for pointing at it). */
  pinScreenPosition(i: number): { x: number; y: number } {
    const p = new THREE.Vector3(this.baseX[i], this.heights[i] + STUB_MM * 0.5, this.baseZ[i]);
    p.project(this.camera);
    const rect = this.renderer.domElement.getBoundingClientRect();
    return { x: rect.left + ((p.x + 1) / 2) * rect.width, y: rect.top + ((1 - p.y) / 2) * rect.height };
  }

  /** The pin under the pointer: the nearest whose cell (a pin owns its square of the grid, so
   * there are no gaps to miss on a dense array), from the plate to the pin's top, the pointer's
   * ray enters; null if none. */
  private pick(e: PointerEvent): number | null {
    const rect = this.renderer.domElement.getBoundingClientRect();
    this.ndc.set(((e.clientX - rect.left) / rect.width) * 2 - 1, -((e.clientY - rect.top) / rect.height) * 2 + 1);
    this.raycaster.setFromCamera(this.ndc, this.camera);
    const { origin, direction } = this.raycaster.ray;
    return this.firstPinAlong(origin, direction, this.device.pin_pitch_mm * 0.5).index;
  }

  /** The first pin a ray from `o` along `d` (unit) enters, each pin a box of half-width `r`
   * from the plate to its top, and how far along the ray (mm); index null if none. O(pins)
   * arithmetic (a slab test per pin), no triangles. */
  private firstPinAlong(o: THREE.Vector3, d: THREE.Vector3, r: number): { index: number | null; at: number } {
    // Where the ray is within [lo, hi] along one axis: [enter, leave] in ray lengths.
    const slab = (origin: number, dir: number, lo: number, hi: number): [number, number] => {
      if (dir === 0) return origin >= lo && origin <= hi ? [-Infinity, Infinity] : [Infinity, -Infinity];
      const t1 = (lo - origin) / dir, t2 = (hi - origin) / dir;
      return t1 < t2 ? [t1, t2] : [t2, t1];
    };
    let best: number | null = null;
    let nearest = Infinity;
    for (let i = 0; i < this.count; i++) {
      const [x0, x1] = slab(o.x, d.x, this.baseX[i] - r, this.baseX[i] + r);
      const [z0, z1] = slab(o.z, d.z, this.baseZ[i] - r, this.baseZ[i] + r);
      const [y0, y1] = slab(o.y, d.y, 0, this.heights[i] + STUB_MM);
      const enter = Math.max(x0, z0, y0), leave = Math.min(x1, z1, y1);
      if (leave >= Math.max(enter, 0) && enter < nearest) {
        nearest = enter;
        best = i;
      }
    }
    return { index: best, at: nearest };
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
    // The array is framed by the vertical field of view: a view narrower than it is tall widens
    // the field in proportion, so the array still fits across it.
    this.camera.zoom = Math.min(1, w / h);
    this.camera.updateProjectionMatrix();
    this.needsRender = true;
  }
}
