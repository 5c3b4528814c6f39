// Talking to the device's server: HTTP calls and the WebSocket (messages as in
// python/digital_clay/server/websocket.schema.json; telemetry comes binary, docs/websocket.md).
// Pin arrays are flat, row-major.

export interface Choice {
  name: string;
  description: string;
}

export interface DeviceInfo {
  name: string;
  rows: number;
  cols: number;
  stroke_mm: number;
  pin_pitch_mm: number;
  period_s: number;
  simulated: boolean;
  /** The serial port of a device on a link; null for the twin. */
  port: string | null;
  /** The velocity estimator telemetry's velocities come from; null when none is carried. */
  velocity_estimator?: string | null;
}

export interface ParamSpec {
  name: string;
  unit: string;
  default: number;
  min: number;
  max: number;
  step: number | null;
}

export interface PrimitiveSpec {
  name: string;
  params: ParamSpec[];
}

/** One parameter of a haptic mode or material, from the core's catalog: SI units ("flag": a boolean). */
export interface HapticParam {
  name: string;
  unit: string;
  default: number;
  min: number;
  max: number;
  doc: string;
}

/** A refresh's state: idle, queued (asked, not yet taken by the loop), planning (the planned
 * schedule's search) or refreshing; the pins within the refresh's tolerance of their target;
 * the device time it has run, s; and, once it has made progress, an estimate of the time left
 * at its pace so far, s. */
export interface RefreshProgress {
  state: "idle" | "queued" | "planning" | "refreshing";
  on_target: number;
  pins: number;
  elapsed_s: number;
  eta_s: number | null;
}

/** A haptic mode or material with its parameters. */
export interface HapticChoice extends Choice {
  params: HapticParam[];
  /** A mode: the largest push a touched pin resists on this device, in words. */
  resists?: string | null;
  /** A mode: the push beyond which a touched pin gives way, N. */
  max_force_n?: number | null;
}

/** A material given to a rectangle of pins, with all its parameters (SI). */
export interface MaterialState {
  material: string;
  params: Record<string, number | boolean>;
  region: { x: number; y: number; width: number; height: number };
}

/** The haptic mode in force with its parameters (SI), and the materials by region (later over earlier). */
export interface HapticState {
  mode: string;
  params: Record<string, number | boolean>;
  regions: MaterialState[];
}

/** The supply-pressure controllers and the setpoints taken, psi gauge. */
export interface SupplySpec {
  controllers: Choice[];
  min_psi: number;
  max_psi: number;
}

export interface Hello {
  type: "hello";
  protocol: number;
  /** The server's session, new each time the server starts. */
  session: string;
  device: DeviceInfo;
  /** The surface's modes: display, off. */
  modes: Choice[];
  haptic_modes: HapticChoice[];
  materials: HapticChoice[];
  observers: string[];
  primitives: PrimitiveSpec[];
  supply: SupplySpec;
  limits: { max_press_depth_mm: number; max_press_force_n: number; [key: string]: number };
}

export interface PinDetail {
  x: number;
  y: number;
  height_mm: number;
  target_mm: number | null;
  velocity_mm_s: number;
  force_n: number;
  force_valid: boolean;
  true_force_n: number | null;
  /** The pin's height in the shape last displayed, as asked for (moulding moves target_mm, not this), mm. */
  shape_mm: number;
  /** Height the haptic mode renders the pin at, mm; null when it renders none. */
  haptic_target_mm: number | null;
  haptic_force_n: number;
  material: string;
}

/** The status flags a device on a serial link sends with every frame. */
export interface DeviceStatus {
  armed: boolean;
  fault_latched: boolean;
  watchdog: boolean;
  estop: boolean;
  pump_lost: boolean;
  sensor_fault: boolean;
}

/** A fault the device reported (or the host saw on the link); `pin` is row-major, or null. */
export interface DeviceFault {
  time_s: number;
  fault: string;
  pin: number | null;
}

/** The serial link to a device (counts since the port was opened) and what the device reports. */
export interface LinkHealth {
  /** Frames arrived within the last 0.25 s; while false the flags are the last ones received. */
  receiving: boolean;
  frames: number;
  frames_lost: number;
  crc_errors: number;
  malformed: number;
  latency_ms: number;
  latency_max_ms: number;
  timeouts: number;
  reconnects: number;
  status: DeviceStatus;
  /** The newest faults, oldest first. */
  faults: DeviceFault[];
  faults_total: number;
}

/** Every pin's signals in a telemetry frame, flat row-major (index x + cols·y), decoded from the
 * binary message by {@link decodeTelemetry}. */
export interface PinArrays {
  /** Measured heights, mm; NaN where the sensor gives no reading. */
  heights_mm: Float64Array;
  /** Displayed shape, mm; NaN where none is shown. */
  target_mm: Float64Array;
  velocity_mm_s: Float64Array;
  /** Force estimates of the subscribed observer, N, pushing down. */
  force_n: Float64Array;
  /** The twin's true contact forces, N; null on hardware. */
  true_force_n: Float64Array | null;
  /** 1 where the pin is in contact, else 0. */
  contact: Uint8Array;
  /** 1 where the pin is in the hot area, else 0. */
  hot_area: Uint8Array;
  /** 1 where the force estimate is valid, else 0. */
  force_valid: Uint8Array;
  /** 1 where the surface level takes a finger to be on the pin (the hot area, or a light touch on
   *  a pin it keeps sealed), else 0; absent in a replay. */
  touch_sensed?: Uint8Array;
  /** 1 where the pin is out of service (a failed check), else 0; absent in a replay. */
  disabled?: Uint8Array;
}

/** A pin out of service, with why (a failed check). */
export interface DisabledPin {
  x: number;
  y: number;
  reason: string;
}

/** A pin whose model, measured in use, left its calibrated band. */
export interface DriftedPin {
  x: number;
  y: number;
  /** What drifted: leakage, friction, sensor zero. */
  quantities: string[];
  /** Each drifted value against its band, in words. */
  message: string;
}

/** A telemetry frame: the binary message's pin arrays and its JSON trailer. */
export interface Telemetry extends PinArrays {
  type: "telemetry";
  seq: number;
  time_s: number;
  rows: number;
  cols: number;
  supply_psi: number;
  /** Supply-pressure setpoint, psi; null when the line is on its regulator. */
  supply_target_psi: number | null;
  supply_controller: string | null;
  /** The supervisor reports the pump lost. */
  supply_lost: boolean;
  busy: boolean;
  /** What the surface's refresh is doing, with its progress. */
  refresh: RefreshProgress;
  observer: string;
  /** The surface's mode: display or off. */
  mode: string;
  material: string;
  haptic: HapticState;
  /** The simulated finger: pressing to a depth (depth_mm) or with a force (force_n, N). */
  finger: { pins: number[][]; depth_mm: number | null; force_n: number | null } | null;
  pin: PinDetail;
  /** Pins out of service, with why. */
  disabled_pins: DisabledPin[];
  /** Pins whose model left its calibrated band in use. */
  drifted_pins?: DriftedPin[];
  loop: {
    rate_hz: number;
    nominal_rate_hz: number;
    ticks: number;
    overruns: number;
    skipped: number;
    faults: number;
    rejected: number;
    running: boolean;
    overruns_recent: number;
    skipped_recent: number;
    window_s: number;
    behind: boolean;
  };
  /** The recording under way or the last one; what a recording takes (a large array records one tick in several). */
  recording: { active: boolean; seconds: number; limit_s: number; available: boolean; rate_hz: number; bytes_per_s: number };
  /** The serial link and the device's status flags; null (or absent) for the twin. */
  link?: LinkHealth | null;
}

export interface ErrorFrame {
  type: "error";
  id: number | string | null;
  error: string;
  message: string;
}

type Frame = Hello | ErrorFrame | { type: "ack" | "pong"; id: number | string | null; result?: object };

// --- binary telemetry (docs/websocket.md; protocol.encode_telemetry on the server) ------------

/** "DCTF" read as a little-endian uint32. */
const TELEMETRY_MAGIC = 0x46544344;
const TELEMETRY_VERSION = 1;
const HEADER_BYTES = 32;
/** The count that stands for "no value". */
const NO_VALUE = -32768;
const LITTLE_ENDIAN = new Uint8Array(new Uint16Array([1]).buffer)[0] === 1;

/** `n` little-endian int16 values at `offset` (a view where the platform is little-endian). */
function int16s(buffer: ArrayBuffer, offset: number, n: number): Int16Array {
  if (LITTLE_ENDIAN) return new Int16Array(buffer, offset, n);
  const view = new DataView(buffer, offset, 2 * n);
  return Int16Array.from({ length: n }, (_, i) => view.getInt16(2 * i, true));
}

/** Decode a binary telemetry message: header, int16 pin arrays (count × scale, the scales in
 * millionths of mm, mm/s and N), flags, JSON trailer. Throws an Error saying what is wrong. */
export function decodeTelemetry(buffer: ArrayBuffer): Telemetry {
  if (buffer.byteLength < HEADER_BYTES) throw new Error(`telemetry message of ${buffer.byteLength} bytes: too short`);
  const h = new DataView(buffer);
  if (h.getUint32(0, true) !== TELEMETRY_MAGIC) throw new Error("binary message is not telemetry (no DCTF magic)");
  const version = h.getUint16(4, true);
  if (version !== TELEMETRY_VERSION) throw new Error(`binary telemetry version ${version} is not understood (this page reads ${TELEMETRY_VERSION})`);
  let offset = h.getUint16(6, true);
  const rows = h.getUint16(12, true), cols = h.getUint16(14, true), mask = h.getUint32(16, true);
  const heightLsb = h.getUint32(20, true), velocityLsb = h.getUint32(24, true), forceLsb = h.getUint32(28, true);
  const n = rows * cols;
  const need = (bytes: number, what: string) => {
    if (offset + bytes > buffer.byteLength) throw new Error(`telemetry message of ${buffer.byteLength} bytes is cut short in ${what}`);
  };
  const values = (bit: number, scale: number, what: string): Float64Array | null => {
    if (!((mask >> bit) & 1)) return null;
    need(2 * n, what);
    const counts = int16s(buffer, offset, n);
    offset += 2 * n;
    const out = new Float64Array(n);
    for (let i = 0; i < n; i++) out[i] = counts[i] === NO_VALUE ? NaN : (counts[i] * scale) / 1e6;
    return out;
  };
  const heights = values(0, heightLsb, "heights"), target = values(1, heightLsb, "targets");
  const velocity = values(2, velocityLsb, "velocities"), force = values(3, forceLsb, "forces");
  const trueForce = values(4, forceLsb, "true forces");
  if (!heights || !target || !velocity || !force || !((mask >> 5) & 1)) throw new Error(`telemetry without the pin arrays the page draws (field mask ${mask})`);
  need(n, "flags");
  const flags = new Uint8Array(buffer, offset, n);
  offset += n;
  const contact = new Uint8Array(n), hot = new Uint8Array(n), valid = new Uint8Array(n), sensed = new Uint8Array(n);
  for (let i = 0; i < n; i++) {
    contact[i] = flags[i] & 1;
    hot[i] = (flags[i] >> 1) & 1;
    valid[i] = (flags[i] >> 2) & 1;
    sensed[i] = (flags[i] >> 3) & 1;
  }
  const trailer = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, offset)));
  const disabled = new Uint8Array(n);
  for (const p of (trailer.disabled_pins ?? []) as DisabledPin[]) {
    if (p.x >= 0 && p.x < cols && p.y >= 0 && p.y < rows) disabled[p.x + cols * p.y] = 1;
  }
  return { ...trailer, rows, cols, heights_mm: heights, target_mm: target, velocity_mm_s: velocity, force_n: force,
           true_force_n: trueForce, contact, hot_area: hot, force_valid: valid, touch_sensed: sensed, disabled };
}

/** What the link has received: telemetry messages and their bytes, since it was made. */
export interface TelemetryStats {
  frames: number;
  bytes: number;
  /** Size of the last telemetry message, bytes. */
  lastBytes: number;
  /** Time spent decoding them, ms in all. */
  decodeMs: number;
  /** Time spent showing them (the page's handler: the view, the panels, the plots), ms in all. */
  handleMs: number;
}

/** The token the page was opened with (`?token=`), passed on to every request. */
const token = new URLSearchParams(location.search).get("token");

/** A URL of the API with the token attached (for links a browser follows by itself). */
export function apiUrl(path: string, query: Record<string, string> = {}): string {
  const params = new URLSearchParams(query);
  if (token) params.set("token", token);
  const q = params.toString();
  return q ? `${path}?${q}` : path;
}

/** A refusal of the HTTP API: the server's message, its error code and the HTTP status. */
export class ApiError extends Error {
  constructor(message: string, readonly status: number, readonly code: string) {
    super(message);
  }
}

/** Call the HTTP API; rejects with an {@link ApiError} carrying the server's message when it refuses. */
export async function call(method: string, path: string, body?: unknown, contentType = "application/json"): Promise<any> {
  const headers: Record<string, string> = {};
  if (token) headers["Authorization"] = `Bearer ${token}`;
  let payload: BodyInit | undefined;
  if (body !== undefined) {
    headers["Content-Type"] = contentType;
    payload = contentType === "application/json" ? JSON.stringify(body) : (body as BodyInit);
  }
  let response: Response;
  try {
    response = await fetch(path, { method, headers, body: payload });
  } catch {
    throw new ApiError("the server cannot be reached", 0, "unreachable");
  }
  const text = await response.text();
  let data: any = {};
  try {
    data = text ? JSON.parse(text) : {};
  } catch {
    data = { message: text };
  }
  if (!response.ok) {
    // Every refusal carries the error body {error, message}.
    const detail = data.message ?? text;
    throw new ApiError(String(detail), response.status, data.error ?? "invalid");
  }
  return data;
}

/** The link's state: connected, or when the next attempt to reconnect is made. */
export interface LinkStatus {
  connected: boolean;
  /** Failed attempts since the link was last up. */
  attempt: number;
  /** Delay before the next attempt, ms (0 while connected). */
  retryInMs: number;
}

export interface Handlers {
  hello(h: Hello): void;
  telemetry(t: Telemetry): void;
  error(e: ErrorFrame): void;
  status(s: LinkStatus): void;
}

/** First and longest delay between attempts to reconnect, ms (doubling in between). */
const RETRY_FIRST_MS = 1000;
const RETRY_MAX_MS = 16000;
/** A connection that brings no frame for this long is taken as lost, ms. */
const SILENCE_MS = 4000;

/** The WebSocket to /api/ws, reconnecting after a drop with exponential back-off. */
export class Link {
  private socket: WebSocket | null = null;
  private nextId = 1;
  private attempt = 0;
  private timer: number | null = null;

  private lastFrameAt = 0;
  private lastDecodeError = "";
  /** Telemetry received so far (for the loop-health panel and the tests). */
  readonly stats: TelemetryStats = { frames: 0, bytes: 0, lastBytes: 0, decodeMs: 0, handleMs: 0 };

  constructor(private handlers: Handlers) {
    this.open();
    window.setInterval(() => {
      const socket = this.socket;
      if (socket?.readyState === WebSocket.OPEN && performance.now() - this.lastFrameAt > SILENCE_MS) socket.close();
    }, 1000);
  }

  /** Try again at once instead of waiting for the next attempt. */
  retryNow(): void {
    if (this.timer === null) return;
    clearTimeout(this.timer);
    this.timer = null;
    this.open();
  }

  private open(): void {
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const socket = new WebSocket(`${scheme}://${location.host}${apiUrl("/api/ws")}`);
    this.socket = socket;
    socket.onopen = () => {
      this.attempt = 0;
      this.lastFrameAt = performance.now();
      this.handlers.status({ connected: true, attempt: 0, retryInMs: 0 });
    };
    socket.onclose = () => {
      if (this.socket !== socket) return;
      const delay = Math.min(RETRY_FIRST_MS * 2 ** this.attempt, RETRY_MAX_MS);
      this.attempt += 1;
      this.handlers.status({ connected: false, attempt: this.attempt, retryInMs: delay });
      this.timer = window.setTimeout(() => {
        this.timer = null;
        this.open();
      }, delay);
    };
    socket.binaryType = "arraybuffer";
    socket.onmessage = (event) => {
      this.lastFrameAt = performance.now();
      if (event.data instanceof ArrayBuffer) {
        // Telemetry is binary; a frame that does not decode is reported once per cause and skipped.
        let frame: Telemetry;
        const start = performance.now();
        try {
          frame = decodeTelemetry(event.data);
        } catch (e) {
          const message = `telemetry not understood: ${(e as Error).message}`;
          if (message !== this.lastDecodeError) this.handlers.error({ type: "error", id: null, error: "malformed", message });
          this.lastDecodeError = message;
          return;
        }
        this.stats.frames += 1;
        this.stats.bytes += event.data.byteLength;
        this.stats.lastBytes = event.data.byteLength;
        const decoded = performance.now();
        this.stats.decodeMs += decoded - start;
        try {
          this.handlers.telemetry(frame);
        } finally {
          // Say it was taken (even if showing it failed): the server then keeps at most two
          // frames on their way, so a page that falls behind gets the newest state, not
          // seconds of queued frames.
          this.send({ type: "seen", seq: frame.seq });
        }
        this.stats.handleMs += performance.now() - decoded;
        return;
      }
      const frame = JSON.parse(event.data as string) as Frame;
      if (frame.type === "hello") this.handlers.hello(frame);
      else if (frame.type === "error") this.handlers.error(frame);
    };
  }

  /** Send a command; false if not connected. */
  send(message: Record<string, unknown>): boolean {
    if (this.socket?.readyState !== WebSocket.OPEN) return false;
    this.socket.send(JSON.stringify({ id: this.nextId++, ...message }));
    return true;
  }
}
