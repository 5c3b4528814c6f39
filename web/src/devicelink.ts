// The device-link panel: for a device on a serial link, the link's counters, the status flags the
// device sends with every frame, its fault log and the button that clears a latched fault.

import type { DeviceInfo, DeviceStatus, Telemetry } from "./api";

/** Faults of the log shown, newest first. */
const FAULTS_SHOWN = 5;

/** Each status flag: its name when set and when clear, and whether being set is bad. */
const FLAGS: { key: keyof DeviceStatus; on: string; off: string; bad: boolean; title: string }[] = [
  { key: "armed", on: "armed", off: "disarmed", bad: false, title: "Armed: the device applies the commands it is sent" },
  { key: "fault_latched", on: "FAULT LATCHED", off: "no fault", bad: true,
    title: "A latched fault keeps the device in its safe state (every valve closed) until it is cleared" },
  { key: "watchdog", on: "WATCHDOG", off: "watchdog ok", bad: true,
    title: "The watchdog trips when no valid command comes in time (20 ms)" },
  { key: "estop", on: "E-STOP", off: "e-stop ok", bad: true, title: "The emergency stop" },
  { key: "pump_lost", on: "PUMP LOST", off: "pump ok", bad: true, title: "The device reports the pump's pressure lost" },
  { key: "sensor_fault", on: "SENSOR FAULT", off: "sensors ok", bad: true,
    title: "A height sensor is stuck or at its rail" },
];

export interface LinkPanelHooks {
  /** Ask the server to clear the latched fault; resolves to its answer (null if refused). */
  clearFault(): Promise<{ fault_latched?: boolean; message?: string } | null>;
  message(text: string): void;
}

const $ = (id: string) => document.getElementById(id) as HTMLElement;

export class LinkPanel {
  private cols = 1;
  private port: string | null = null;
  private offline = false;
  private clearing = false;
  /** Whether the last frame said the fault was latched (a new latch clears the "cleared" note). */
  private latched = false;
  private rate: { time_s: number; frames: number; perSecond: number | null } | null = null;
  private flags = new Map<keyof DeviceStatus, HTMLElement>();
  /** The chip that says no frames come: the flags beside it are then only the last ones heard. */
  private linkChip: HTMLElement;

  constructor(private hooks: LinkPanelHooks) {
    const box = $("dl-flags");
    this.linkChip = document.createElement("span");
    this.linkChip.className = "flag bad";
    this.linkChip.dataset.flag = "link";
    this.linkChip.textContent = "NO LINK";
    this.linkChip.title = "No frames come from the device: the flags beside are the last ones it sent, not its state now";
    this.linkChip.hidden = true;
    box.append(this.linkChip);
    for (const f of FLAGS) {
      const chip = document.createElement("span");
      chip.className = "flag";
      chip.dataset.flag = f.key;
      chip.title = f.title;
      box.append(chip);
      this.flags.set(f.key, chip);
    }
    $("clear-fault").addEventListener("click", () => this.clear());
    $("fault-clear").addEventListener("click", () => this.clear());
  }

  /** Turn the buttons off while the page is not connected. */
  setOffline(offline: boolean): void {
    this.offline = offline;
    for (const id of ["clear-fault", "fault-clear"]) (document.getElementById(id) as HTMLButtonElement).disabled = offline;
  }

  /** The warning across the view: a latched fault (with Clear fault), or a link that is down. */
  private showWarning(t: Telemetry, link: NonNullable<Telemetry["link"]>): void {
    const s = link.status;
    const warning = $("fault-warning");
    const newest = link.faults[link.faults.length - 1];
    const bold = (text: string) => Object.assign(document.createElement("b"), { textContent: text });
    const text = $("fault-warning-text");
    if (!link.receiving) {
      text.replaceChildren(bold("LINK DOWN"), document.createTextNode(t.loop.running
        ? ` · No frames from the device${this.port ? ` on ${this.port}` : ""}: the host retries for a few seconds in ` +
          "the safe state. The status flags are the last ones received."
        : ` · The link to the device${this.port ? ` on ${this.port}` : ""} was lost and the loop has stopped; the ` +
          "device's watchdog holds it in its safe state. Restart the server once the device is back."));
    } else if (s.fault_latched) {
      const why = s.estop ? "the emergency stop" : s.watchdog ? "its watchdog (no valid command came in time)"
        : newest ? newest.fault : "a fault";
      text.replaceChildren(bold("DEVICE FAULT LATCHED"), document.createTextNode(
        ` · Tripped by ${why}: the device is in its safe state (every valve closed) and ignores commands until the ` +
        "fault is cleared."));
    }
    warning.hidden = link.receiving && !s.fault_latched;
    warning.classList.toggle("silent", !link.receiving);
  }

  /** Show the panel for a device on a serial link, hide it for the twin. */
  setUp(device: DeviceInfo): void {
    this.cols = device.cols;
    this.port = device.port;
    this.rate = null;
    $("device-link").hidden = device.simulated;
    $("dl-port").textContent = device.port ? `· ${device.port}` : "";
  }

  update(t: Telemetry): void {
    const link = t.link;
    const panel = $("device-link");
    if (!link) {
      panel.hidden = true;
      $("fault-warning").hidden = true;
      return;
    }
    panel.hidden = false;
    const s = link.status;
    const stale = !link.receiving;
    this.linkChip.hidden = !stale;
    for (const f of FLAGS) {
      const chip = this.flags.get(f.key)!;
      const on = s[f.key];
      chip.dataset.on = String(on);
      if (stale) {
        // Nothing comes from the device: what it last said, greyed, not its state now.
        chip.textContent = `${on ? f.on : f.off} (last known)`;
        chip.className = "flag stale";
        chip.title = `${f.title}. The link is down: this is the last status the device sent.`;
        continue;
      }
      chip.textContent = on ? f.on : f.off;
      chip.title = f.title;
      // Armed is good and disarmed a warning; every other flag is bad when set.
      const tone = f.bad ? (on ? "bad" : "ok") : on ? "good" : "warn";
      chip.className = `flag ${tone}`;
    }
    panel.classList.toggle("latched", s.fault_latched);
    panel.classList.toggle("silent", !link.receiving);
    panel.dataset.latched = String(s.fault_latched);
    panel.dataset.armed = String(s.armed);
    panel.dataset.frames = String(link.frames);

    this.showWarning(t, link);

    this.countRate(t.time_s, link.frames);
    const perSecond = this.rate?.perSecond;
    $("dl-frames").textContent = `${link.frames}` +
      (!link.receiving ? " · none now" : perSecond != null ? ` · ${perSecond.toFixed(0)}/s` : "");
    $("dl-frames").classList.toggle("bad", !link.receiving);
    $("dl-lost").textContent = String(link.frames_lost);
    $("dl-lost").classList.toggle("bad", link.frames_lost > 0);
    $("dl-crc").textContent = `${link.crc_errors} / ${link.malformed}`;
    $("dl-crc").classList.toggle("bad", link.crc_errors + link.malformed > 0);
    $("dl-latency").textContent = `${link.latency_ms.toFixed(2)} / ${link.latency_max_ms.toFixed(2)} ms`;
    $("dl-reconnects").textContent = `${link.reconnects} / ${link.timeouts}`;

    const faults = link.faults.slice(-FAULTS_SHOWN).reverse();
    $("dl-fault-count").textContent = link.faults_total ? `(${link.faults_total} in all, newest first)` : "";
    const list = $("dl-faults");
    if (!faults.length) {
      const none = document.createElement("li");
      none.className = "dim";
      none.textContent = "none reported";
      list.replaceChildren(none);
    } else {
      list.replaceChildren(...faults.map((f) => {
        const item = document.createElement("li");
        const when = document.createElement("span");
        when.className = "t";
        when.textContent = `${f.time_s.toFixed(2)} s`;
        const pin = f.pin === null ? "" : ` · pin (${f.pin % this.cols}, ${Math.floor(f.pin / this.cols)})`;
        item.append(when, document.createTextNode(` ${f.fault}${pin}`));
        return item;
      }));
    }
    if (!this.clearing) {
      for (const id of ["clear-fault", "fault-clear"]) {
        (document.getElementById(id) as HTMLButtonElement).disabled = this.offline || !link.receiving;
      }
    }
    const button = $("clear-fault") as HTMLButtonElement;
    const something = s.fault_latched || s.watchdog || s.estop || s.sensor_fault;
    button.classList.toggle("urgent", s.fault_latched);
    // Only a new latch takes the note back: a frame sent before the clear still says latched.
    if (s.fault_latched && !this.latched && $("clear-fault-state").textContent === "cleared") {
      $("clear-fault-state").textContent = "";
    }
    this.latched = s.fault_latched;
    button.title = !link.receiving ? "No frames from the device: nothing would carry the request"
      : something ? "Ask the device to clear its latched fault and leave its safe state"
      : "Nothing is latched; this asks the device to clear a latched fault";
  }

  /** Frames per second of the link, over at least a second of the loop's clock. */
  private countRate(time_s: number, frames: number): void {
    if (!this.rate || frames < this.rate.frames || time_s < this.rate.time_s) {
      this.rate = { time_s, frames, perSecond: null };
      return;
    }
    const span = time_s - this.rate.time_s;
    if (span >= 1.0) this.rate = { time_s, frames, perSecond: (frames - this.rate.frames) / span };
  }

  private async clear(): Promise<void> {
    const buttons = ["clear-fault", "fault-clear"].map((id) => document.getElementById(id) as HTMLButtonElement);
    for (const b of buttons) b.disabled = true;
    this.clearing = true;
    $("clear-fault-state").textContent = "clearing …";
    try {
      const answer = await this.hooks.clearFault();
      if (answer === null) {
        $("clear-fault-state").textContent = "";
      } else if (answer.fault_latched) {
        $("clear-fault-state").textContent = "still latched";
        this.hooks.message(`The fault is still latched: ${answer.message ?? "the device did not clear it"}`);
      } else {
        $("clear-fault-state").textContent = "cleared";
      }
    } finally {
      this.clearing = false;
      for (const b of buttons) b.disabled = this.offline;
    }
  }
}
