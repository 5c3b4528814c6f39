// Talking to the device's server: HTTP calls and the WebSocket (messages as in
// python/digital_clay/server/websocket.schema.json). Pin arrays are flat, row-major.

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
}

export interface Hello {
  type: "hello";
  protocol: number;
  device: DeviceInfo;
  modes: Choice[];
  materials: Choice[];
  observers: string[];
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
}

export interface Telemetry {
  type: "telemetry";
  seq: number;
  time_s: number;
  heights_mm: number[];
  target_mm: (number | null)[];
  velocity_mm_s: number[];
  force_n: number[];
  true_force_n: number[] | null;
  contact: boolean[];
  hot_area: boolean[];
  supply_psi: number;
  busy: boolean;
  observer: string;
  mode: string;
  material: string;
  finger: { pins: number[][]; depth_mm: number } | null;
  pin: PinDetail;
  loop: {
    rate_hz: number;
    nominal_rate_hz: number;
    ticks: number;
    overruns: number;
    skipped: number;
    faults: number;
    rejected: number;
    running: boolean;
  };
  recording: { active: boolean; seconds: number; limit_s: number; available: boolean };
}

export interface ErrorFrame {
  type: "error";
  id: number | string | null;
  error: string;
  message: string;
}

type Frame = Hello | Telemetry | ErrorFrame | { type: "ack" | "pong"; id: number | string | null; result?: object };

/** The token the page was opened with (`?token=`), passed on to every request. */
const token = new URLSearchParams(location.search).get("token");

/** A URL of the API with the token attached (for links a browser follows by itself). */
export function apiUrl(path: string, query: Record<string, string> = {}): string {
  const params = new URLSearchParams(query);
  if (token) params.set("token", token);
  const q = params.toString();
  return q ? `${path}?${q}` : path;
}

/** Call the HTTP API; rejects with the server's message when it refuses. */
export async function call(method: string, path: string, body?: unknown, contentType = "application/json"): Promise<any> {
  const headers: Record<string, string> = {};
  if (token) headers["Authorization"] = `Bearer ${token}`;
  let payload: BodyInit | undefined;
  if (body !== undefined) {
    headers["Content-Type"] = contentType;
    payload = contentType === "application/json" ? JSON.stringify(body) : (body as BodyInit);
  }
  const response = await fetch(path, { method, headers, body: payload });
  const text = await response.text();
  const data = text ? JSON.parse(text) : {};
  if (!response.ok) {
    const detail = data.message ?? (Array.isArray(data.detail) ? data.detail.map((d: any) => d.msg).join("; ") : text);
    throw new Error(`${response.status}: ${detail}`);
  }
  return data;
}

export interface Handlers {
  hello(h: Hello): void;
  telemetry(t: Telemetry): void;
  error(e: ErrorFrame): void;
  status(connected: boolean): void;
}

/** The WebSocket to /api/ws, reconnecting after a drop. */
export class Link {
  private socket: WebSocket | null = null;
  private nextId = 1;

  constructor(private handlers: Handlers) {
    this.open();
  }

  private open(): void {
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const socket = new WebSocket(`${scheme}://${location.host}${apiUrl("/api/ws")}`);
    this.socket = socket;
    socket.onopen = () => this.handlers.status(true);
    socket.onclose = () => {
      this.handlers.status(false);
      setTimeout(() => this.open(), 1000);
    };
    socket.onmessage = (event) => {
      const frame = JSON.parse(event.data as string) as Frame;
      if (frame.type === "hello") this.handlers.hello(frame);
      else if (frame.type === "telemetry") this.handlers.telemetry(frame);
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
