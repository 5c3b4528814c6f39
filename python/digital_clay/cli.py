"""The ``dclay`` command line.

    dclay run EXPERIMENT [EXPERIMENT ...] --out DIR [--seed N]
    dclay serve [--device sim|NAME|serial:PATH] [--host H] [--port P] [--token T]
                [--net-name NAME [--listen EP] [--connect EP] [--mirror PEER] ...]   (on Zenoh)
    dclay link A B [--delay-ms MS] [--loss F]      (two served twins mirroring each other's touches)
    dclay link A B --force [--remote-spring N_PER_M]   (B's environment felt on A)
    dclay tiles [--grid 2x2] [--tile 20x20]        (tiles in their own processes, one UI over them)
    dclay emulate --pty [--device NAME] [--drop-rate R] [--corrupt-rate R] [--delay-ms MS] ...
    dclay link-budget [--sizes N ...] [--rate HZ]
    dclay demo [--port P]          (the simulated 5x5 device with the browser UI)
    dclay demo --scenario [--out DIR]
    dclay reproduce CHAPTER [CHAPTER ...] --out DIR
    dclay calibrate --device NAME|PATH|serial:PATH --out unit.toml [--twin FILE] [--twin-set KEY=VALUE ...]
    dclay design feedforward [--device NAME]
    dclay design grid --from gt-5x5 --rows 100 --cols 100 --name gt-100x100
    dclay schema                   (rewrite the WebSocket messages' JSON Schema)
    dclay device [NAME]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import experiments
from ._devices import load_device


def _run(args) -> int:
    for name in args.experiment:
        folder = Path(args.out) / name if len(args.experiment) > 1 else Path(args.out)
        metrics = experiments.get(name)(folder, seed=args.seed, show_progress=not args.quiet)
        print(f"{name}: wrote {folder.resolve()}")
        if name == "calibration":
            from .experiments.calibration import table

            print(table(metrics))
            if not metrics["all_ok"]:
                print("calibration: some rows are outside their tolerance", file=sys.stderr)
                return 1
    return 0


def _build_ui(static_dir: Path) -> None:
    """Build the browser UI from the repository's web/ folder if it is missing (an editable
    install from a clone); otherwise say that only the API is served."""
    import shutil
    import subprocess

    web = Path(__file__).resolve().parents[2] / "web"
    npm = shutil.which("npm")
    if (web / "package.json").is_file() and npm:
        print(f"dclay: building the browser UI in {web} (npm) …", flush=True)
        for step in (["ci", "--no-audit", "--no-fund", "--loglevel=error"], ["run", "build"]):
            if subprocess.run([npm, *step], cwd=web).returncode != 0:
                print(f"dclay: `npm {' '.join(step)}` failed in {web}", file=sys.stderr)
                break
    if not (static_dir / "index.html").is_file():
        print("dclay: the browser UI is not built (run `make web`); serving the API only", file=sys.stderr)


def _net_node(args):
    """The ``attach`` hook that puts the served device on Zenoh (``--net-name``), or None."""
    net_options = (args.listen, args.connect, args.mirror, args.link_delay_ms, args.link_loss,
                   getattr(args, "remote_environment", False), getattr(args, "render_environment", None),
                   getattr(args, "environment_spring", None))
    if args.net_name is None:
        if any(net_options):
            raise ValueError("--listen, --connect, --mirror, --link-delay-ms and --link-loss need --net-name NAME "
                             "(the device's name on Zenoh)")
        return None
    from .net.node import LinkShim, NetNode
    from .net.session import NetConfig

    from .net.session import check_name

    for name in [args.net_name, *(args.mirror or []), *(args.render_environment or [])]:
        check_name(name)
    if args.remote_environment and not args.mirror:
        raise ValueError("--remote-environment pushes this device's pins by a peer's touches: it needs --mirror PEER")
    config = NetConfig(mode=args.zenoh_mode, listen=list(args.listen or []), connect=list(args.connect or []))
    shim = LinkShim(delay_s=(args.link_delay_ms or 0.0) * 1e-3, loss=args.link_loss or 0.0, seed=args.seed)

    def attach(service, loop):
        spring = (None if args.environment_spring is None
                  else (args.environment_spring, args.environment_height_mm * 1e-3))
        node = NetNode(service, args.net_name, config, mirror=tuple(args.mirror or ()), heights_hz=args.heights_hz,
                       shim=shim, probe=args.remote_environment, render_from=tuple(args.render_environment or ()),
                       environment_spring=spring)
        detach = node.attach(service, loop)
        print(f"dclay: on Zenoh as clay/{args.net_name} (listen {config.listen or '-'}, connect "
              f"{config.connect or '-'}, mirroring {list(node.mirror) or '-'})", flush=True)
        return detach

    return attach


def _serve(args) -> int:
    from .server import STATIC_DIR, serve

    if not (STATIC_DIR / "index.html").is_file():
        _build_ui(STATIC_DIR)
    origins = tuple(args.allow_origin or ())
    attach = _net_node(args)
    try:
        serve(device=args.device, host=args.host, port=args.port, token=args.token, allowed_origins=origins,
              record_limit_s=args.record_limit, seed=args.seed, record_dir=args.record_dir,
              rows=args.rows, cols=args.cols, attach=attach, twin=args.twin,
              on_ready=lambda url: print(f"Digital Clay is serving {url}  (Ctrl-C stops)", flush=True))
    except KeyboardInterrupt:
        pass  # the server has shut down and the loop has stopped (serve's finally) before this
    print("dclay: stopped; the device was left in its safe state", flush=True)
    return 0


def _link(args) -> int:
    from .net.launch import run_link

    return run_link(args.names[0], args.names[1], device=args.device, ports=tuple(args.ports),
                    endpoint=args.endpoint, delay_ms=args.delay_ms, loss=args.loss,
                    remote_spring=args.remote_spring if args.force else None)


def _teleop_remote(args) -> int:
    from .net.launch import parse_size
    from .net.session import NetConfig
    from .teleop.remote import run_remote

    size = parse_size(args.size, "--size") if args.size else None
    config = NetConfig(mode=args.zenoh_mode, listen=list(args.listen or []), connect=list(args.connect or []))
    return run_remote(args.scene, args.name, args.operator, args.device, size, config, args.delay_ms * 1e-3, args.loss)


def _teleop(args) -> int:
    import threading

    from .net.launch import Child
    from .net.node import LinkShim
    from .net.session import NetConfig, check_name, free_endpoint
    from .server import STATIC_DIR, serve
    from .teleop import scene as scenes
    from .teleop.operator import TeleopLink

    check_name(args.name), check_name(args.remote_name)
    if args.name == args.remote_name:
        raise ValueError(f"--name and --remote-name are both {args.name!r}: the clay and its remote need two names")
    shim = LinkShim(args.delay_ms * 1e-3, args.loss, args.seed) if (args.delay_ms or args.loss) else None
    # The effector follows the clay's device file: a device name, else the default (sim, serial).
    remote_device = args.remote_device or (args.device if not args.device.startswith(("sim", "serial:")) else "gt-5x5")
    if not args.remote_host:
        # A scene that cannot load is refused here, with its reason, before anything starts.
        from .device import Device

        scenes.load(args.scene, scenes.Effector.of(Device.simulated(1, 1, device=remote_device).params))
    if not (STATIC_DIR / "index.html").is_file():
        _build_ui(STATIC_DIR)
    remote = None
    if args.remote_host:
        config = NetConfig(mode="client", connect=[args.remote_host])
    else:
        endpoint = free_endpoint()
        config = NetConfig(connect=[endpoint])
        remote = Child("teleop-remote", args.scene, "--name", args.remote_name, "--operator", args.name,
                       "--listen", endpoint, "--device", remote_device, "--delay-ms", str(args.delay_ms),
                       "--loss", str(args.loss), label="dclay teleop-remote")
        try:
            remote.wait_for("dclay teleop-remote:", timeout_s=60.0)
        except RuntimeError as e:
            print(f"dclay teleop: the remote did not start: {e}", file=sys.stderr)
            return 2

        def report_exit():
            code = remote.proc.wait()
            if code not in (0, -2, 130):
                print(f"dclay teleop: the remote stopped (exit {code}); its last output:\n"
                      + "".join(remote.lines[-20:]), file=sys.stderr, flush=True)

        threading.Thread(target=report_exit, daemon=True).start()
    link = TeleopLink(args.remote_name, args.name, config, shim=shim)
    try:
        serve(device=args.device, port=args.port, seed=args.seed, attach=link.attach,
              on_ready=lambda url: print(f"Digital Clay is serving {url}  (teleoperating {args.scene} through "
                                         f"{args.remote_name}; Ctrl-C stops)", flush=True))
    except KeyboardInterrupt:
        pass
    finally:
        if remote is not None:
            remote.stop()
    print("dclay: stopped; the device was left in its safe state", flush=True)
    return 0


def _router(args) -> int:
    import threading

    from .net.session import NetConfig, free_endpoint

    config = NetConfig(mode="router", listen=list(args.listen or [free_endpoint()]))
    session = config.open()
    print(f"dclay router: routing on {', '.join(config.listen)} (clients: dclay serve --zenoh-mode client "
          f"--connect {config.listen[0]}; Ctrl-C stops)", flush=True)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    print("dclay router: stopped", flush=True)
    return 0


def _tiles(args) -> int:
    from .net.launch import parse_size
    from .net.tiles import serve_tiles

    return serve_tiles(args.name, parse_size(args.grid, "--grid"), parse_size(args.tile, "--tile"), port=args.port,
                     endpoint=args.endpoint, dead_after_s=args.dead_after_s, spawn=not args.no_spawn)


def _demo(args) -> int:
    if not args.scenario:
        args.device, args.host, args.token, args.allow_origin, args.record_limit = "sim", "127.0.0.1", None, (), 60.0
        args.record_dir = args.rows = args.cols = args.net_name = args.twin = None
        args.listen = args.connect = args.mirror = args.link_delay_ms = args.link_loss = None
        args.remote_environment, args.render_environment, args.environment_spring = False, None, None
        return _serve(args)
    from .demo import run

    run(Path(args.out), seed=args.seed, show_progress=not args.quiet)
    return 0


def _design(args) -> int:
    if args.what == "grid":
        from .design.device_file import write_scaled_device

        if args.rows is None or args.cols is None or args.name is None:
            raise SystemExit("design grid needs --rows, --cols and --name")
        path = write_scaled_device(args.source, args.name, args.rows, args.cols)
        print(f"design grid: wrote {path.resolve()}")
        return 0
    if args.what == "feedforward":
        from .design import feedforward as module
    else:
        from .design import observer_gains as module
    path = module.run(args.device, seed=args.seed)
    print(f"design {args.what}: wrote the [{args.what}] block of {path.resolve()}")
    return 0


def _reproduce(args) -> int:
    from . import reproduce

    for chapter in args.chapter:
        folder = Path(args.out) / chapter if len(args.chapter) > 1 else Path(args.out)
        options = {"quick": True} if args.quick and chapter in reproduce.QUICK else {}
        reproduce.get(chapter)(folder, seed=args.seed, show_progress=not args.quiet, **options)
        print(f"reproduce {chapter}: wrote {(folder / 'report.md').resolve()}")
    return 0


def _schema(_args) -> int:
    from .server.protocol import write_schema

    print(f"schema: wrote {write_schema()}")
    return 0


def _device(args) -> int:
    print(json.dumps(load_device(args.name), indent=2))
    return 0


def _unit(args, command: str):
    """The device a calibration or a check runs on: ``serial:PATH`` with its ``--file``, or a
    twin of ``--device`` (with ``--twin`` and ``--twin-set``). Returns it and its device file."""
    from .device import Device

    if args.device.startswith("serial:"):
        if args.twin or args.twin_set:
            raise ValueError("--twin and --twin-set are for a simulated device, not serial:PATH")
        extra = {"check": False} if command == "check" else {}
        try:
            return Device.serial(args.device[len("serial:"):], device=args.file, **extra), args.file
        except RuntimeError as e:  # the port is missing, busy or silent
            raise ValueError(f"--device {args.device}: {e}") from None
    overrides = {}
    for item in args.twin_set or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--twin-set takes KEY=VALUE (a dotted device-file key), got {item!r}")
        try:
            number = int(value) if value.strip().lstrip("-").isdigit() else float(value)
        except ValueError:
            raise ValueError(f"--twin-set {key.strip()}: {value.strip()!r} is not a number") from None
        overrides[key.strip()] = number
    params = load_device(args.device)
    rows, cols = params["device"]["rows"], params["device"]["cols"]
    try:
        dev = Device.simulated(rows, cols, device=args.device, seed=args.seed, twin=args.twin,
                               twin_overrides=overrides or None)
    except KeyError as e:  # an override's key the file does not have
        raise ValueError(f"--twin-set: {e.args[0]}") from None
    return dev, args.device


def _calibrate(args) -> int:
    """Identify every pin of a device and write its calibrated device file."""
    out = Path(args.out)
    if out.suffix != ".toml":
        raise ValueError(f"--out must name a .toml file, got {args.out}")
    dev, base = _unit(args, "calibrate")
    print(f"dclay calibrate: {dev.rows}x{dev.cols} pins of {base}; every column in turn, every pin sealed "
          f"{args.leak_hold_s:g} s for the leak (parked pins are watched while the others run)",
          file=sys.stderr, flush=True)
    cal = dev.calibrate(out=out, show_progress=not args.quiet, leak_hold_s=args.leak_hold_s)
    print(f"dclay calibrate: wrote {out.resolve()} in {cal.device_time_s:.1f} s of device time, "
          f"{cal.wall_time_s:.1f} s wall time")
    print("  device time by stage: " + ", ".join(f"{name.replace('_', ' ')} {s:.1f} s"
                                                 for name, s in cal.stage_device_s.items())
          + " (leak wait: what the leak test still needed after the last column)")
    print(f"  of the columns' {cal.stage_device_s['columns']:.1f} s, the line runs' measuring needs at least "
          f"{cal.window_device_s:.1f} s (each column's slowest pin across its speed windows)")
    for fault in cal.faults:
        print(f"  pin ({fault.pin[0]}, {fault.pin[1]}) not identified: {fault.reason} (keeps its nominal values)")
    return 0


def _check(args) -> int:
    """Check every pin of a device; exit 1 if one fails."""
    dev, base = _unit(args, "check")
    report = dev.check(disable=False, show_progress=not args.quiet)
    print(report.table())
    failed = report.failed
    print(f"dclay check: {dev.rows}x{dev.cols} pins of {base} in {report.device_time_s:.1f} s of device time: "
          + ("every pin passed" if not failed else f"{len(failed)} failed (a session disables them)"))
    if args.out:
        Path(args.out).write_text(json.dumps(report.as_dict(), indent=2))
        print(f"dclay check: wrote {Path(args.out).resolve()}")
    return 1 if failed else 0


def _emulate(args) -> int:
    """Run the twin behind the device protocol on a pseudo-terminal until Ctrl-C."""
    import time

    from . import _core
    from ._devices import load_device, load_device_text

    if not args.pty:
        raise ValueError("dclay emulate needs --pty (the only transport the emulator has)")
    params = load_device(args.device)
    rows = args.rows or params["device"]["rows"]
    cols = args.cols or params["device"]["cols"]
    text, origin = load_device_text(args.device)
    emulator = _core.Emulator(text, origin, rows, cols, args.seed)
    emulator.inject(drop_rate=args.drop_rate, corrupt_rate=args.corrupt_rate, delay_s=args.delay_ms * 1e-3,
                    stall_s=args.stall_s, stuck_pin=args.stuck_pin, railed_pin=args.railed_pin,
                    pump_lost=args.pump_lost, dead_row_valve=args.dead_row_valve,
                    dead_column_valve=args.dead_column_valve)
    print(emulator.path, flush=True)
    print(f"dclay emulate: {params['device']['name']} {rows}x{cols} behind {emulator.path}; "
          f"open it with --device serial:{emulator.path}. Ctrl-C stops.", file=sys.stderr, flush=True)
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        stats = emulator.stats()
        emulator.stop()
        print(f"dclay emulate: {stats['ticks']} ticks, {stats['commands']} commands applied, "
              f"{stats['bad_frames']} bad frames refused, watchdog trips {stats['watchdog_trips']}",
              file=sys.stderr)
    return 0


def _link_budget(args) -> int:
    """Print the bytes per tick and what each link carries."""
    from . import _core
    from .experiments.common import markdown_table

    rows = []
    for n in args.sizes:
        up, down, links = _core.link_budget(n, n, args.rate)
        rows.append([f"{n}x{n}", up, down, f"{up * args.rate / 1e6:.3f}",
                     *[f"{u * 100:.0f} %" + (" (tiles)" if u > 1 else "") for _, _, _, u in links]])
    names = [name for name, _, _, _ in _core.link_budget(1, 1, args.rate)[2]]
    print(markdown_table(["array", "up [B/tick]", "down [B/tick]", f"up at {args.rate:g} Hz [MB/s]", *names], rows))
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``dclay``."""
    parser = argparse.ArgumentParser(prog="dclay", description="Digital Clay: run experiments on the twin.")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run experiments; each writes PNG plots and metrics.json")
    run.add_argument("experiment", nargs="+", choices=sorted(experiments.EXPERIMENTS), metavar="EXPERIMENT",
                     help=f"one or more of: {', '.join(sorted(experiments.EXPERIMENTS))}")
    run.add_argument("--out", required=True, help="output folder (one sub-folder per experiment if several)")
    run.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default 0)")
    run.add_argument("--quiet", action="store_true", help="no progress bars")
    run.set_defaults(func=_run)
    serve = sub.add_parser("serve", help="serve the HTTP/WebSocket API and the browser UI until Ctrl-C")
    serve.add_argument("--device", default="sim", help="sim (the twin of the gt-5x5), a device name (e.g. gt-100x100: "
                                                       "its twin) or serial:PATH (hardware)")
    serve.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; any other "
                                                           "needs --token)")
    serve.add_argument("--port", type=int, default=8765, help="port (default 8765; 0 picks a free one)")
    serve.add_argument("--token", help="secret every request must carry (Bearer header or ?token=)")
    serve.add_argument("--allow-origin", action="append", metavar="ORIGIN",
                       help="another web origin allowed to use the API from a browser (repeatable)")
    serve.add_argument("--record-limit", type=float, default=60.0, help="longest recording, s (default 60)")
    serve.add_argument("--record-dir", help="where recordings stream to disk as they are taken (default: a new "
                                            "temporary folder)")
    serve.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the twin")
    serve.add_argument("--twin", metavar="FILE", help="a device file of the twin's own (e.g. the unit a calibrated "
                                                      "--device file was taken on); default: --device's")
    serve.add_argument("--rows", type=int, help="rows of the twin (default: the device file's)")
    serve.add_argument("--cols", type=int, help="columns of the twin (default: the device file's)")
    net = serve.add_argument_group("Zenoh (docs/network.md)")
    net.add_argument("--net-name", metavar="NAME", help="put the device on Zenoh as clay/NAME/... (state, commands, "
                                                        "capabilities)")
    net.add_argument("--zenoh-mode", default="peer", choices=["peer", "client", "router"],
                     help="peer (default: no router, multicast scouting off), client (through a router: --connect) "
                          "or router (this device routes for clients that connect to its --listen)")
    net.add_argument("--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on, e.g. "
                                                                           "tcp/127.0.0.1:7447 (repeatable)")
    net.add_argument("--connect", "--peer", action="append", metavar="ENDPOINT",
                     help="endpoint of a peer or router to connect to (repeatable)")
    net.add_argument("--mirror", action="append", metavar="PEER", help="render the touches of device PEER on this "
                                                                       "one (repeatable)")
    net.add_argument("--heights-hz", type=float, default=30.0, help="rate of state/heights, Hz (default 30)")
    net.add_argument("--link-delay-ms", type=float, help="shim: handle what comes from peers this much later, ms")
    net.add_argument("--link-loss", type=float, help="shim: drop this fraction of what comes from peers")
    net.add_argument("--remote-environment", action="store_true",
                     help="the remote site: push the pin of the mirrored peer's touch into what is on it with the "
                          "touch's force (through the supply line), fit its stiffness and publish it on "
                          "state/environment")
    net.add_argument("--render-environment", action="append", metavar="PEER",
                     help="the operator's site: render PEER's environment model by admittance (repeatable)")
    net.add_argument("--environment-spring", type=float, metavar="N_PER_M",
                     help="on the twin: a spring of this stiffness on every pin (the remote environment), N/m")
    net.add_argument("--environment-height-mm", type=float, default=20.0,
                     help="where --environment-spring engages, mm above the bottom stop (default 20)")
    serve.set_defaults(func=_serve)
    link = sub.add_parser("link", help="two served twins, A and B, each with its own UI, mirroring each other's "
                                       "touches over Zenoh (until Ctrl-C)")
    link.add_argument("names", nargs=2, metavar="NAME", help="the two devices' names on Zenoh")
    link.add_argument("--device", default="sim", help="device of both twins (default sim: the gt-5x5)")
    link.add_argument("--ports", type=int, nargs=2, default=[8765, 8766], help="HTTP ports of A and B")
    link.add_argument("--endpoint", help="Zenoh endpoint A listens on (default: a free tcp/127.0.0.1 port)")
    link.add_argument("--delay-ms", type=float, default=0.0, help="shim delay on what each receives, ms")
    link.add_argument("--loss", type=float, default=0.0, help="shim loss on what each receives, fraction")
    link.add_argument("--force", action="store_true",
                      help="the remote-manipulator case: A's touches drive B's pins into B's environment and A renders "
                           "B's fitted stiffness (display a 20 mm plane on both)")
    link.add_argument("--remote-spring", type=float, default=200.0,
                      help="with --force: the spring on B's twin, N/m, engaged at 20 mm (default 200)")
    link.set_defaults(func=_link)
    teleop = sub.add_parser("teleop", help="the clay as the haptic interface of a simulated manipulator: the twin "
                                           "(or a device), a MuJoCo remote and the UI (until Ctrl-C)")
    teleop.add_argument("scene", help="a shipped scene (soft-block, rigid-block, soft-sphere, hinged-lid) or an MJCF "
                                      "file (docs/teleoperation.md)")
    teleop.add_argument("--device", default="sim", help="the local device: sim (the gt-5x5 twin) or serial:PATH")
    teleop.add_argument("--remote-device", default=None,
                        help="the device file whose size, pitch and stroke the avatar pins take (default: --device's "
                             "if it names one, else gt-5x5)")
    teleop.add_argument("--port", type=int, default=8765, help="HTTP port of the UI (default 8765)")
    teleop.add_argument("--name", default="clay", help="the clay's name on Zenoh (default clay)")
    teleop.add_argument("--remote-name", default="remote", help="the remote's name on Zenoh (default remote)")
    teleop.add_argument("--remote-host", metavar="ENDPOINT",
                        help="the remote runs elsewhere (dclay teleop-remote there): reach it through the Zenoh "
                             "router at ENDPOINT, e.g. tcp/10.0.0.2:7447")
    teleop.add_argument("--delay-ms", type=float, default=0.0, help="shim delay on what each side receives, ms")
    teleop.add_argument("--loss", type=float, default=0.0, help="shim loss on what each side receives, fraction")
    teleop.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the twin (default 0)")
    teleop.set_defaults(func=_teleop)
    remote = sub.add_parser("teleop-remote", help="a MuJoCo scene as the remote site of a teleoperated clay "
                                                  "(until Ctrl-C)")
    remote.add_argument("scene", help="a shipped scene or an MJCF file")
    remote.add_argument("--name", default="remote", help="this remote's name on Zenoh (default remote)")
    remote.add_argument("--operator", default="clay", help="the clay it is coupled to (default clay)")
    remote.add_argument("--device", default="gt-5x5", help="the clay's device file: the pins' pitch and stroke")
    remote.add_argument("--size", help="the clay's array, ROWSxCOLS (default the device file's)")
    remote.add_argument("--listen", action="append", metavar="ENDPOINT", help="Zenoh endpoint to listen on")
    remote.add_argument("--connect", action="append", metavar="ENDPOINT", help="Zenoh endpoint to connect to")
    remote.add_argument("--zenoh-mode", default="peer", choices=("peer", "client"),
                        help="peer (default) or client (through a router: --connect ROUTER)")
    remote.add_argument("--delay-ms", type=float, default=0.0, help="shim delay on what it receives, ms")
    remote.add_argument("--loss", type=float, default=0.0, help="shim loss on what it receives, fraction")
    remote.set_defaults(func=_teleop_remote)
    router = sub.add_parser("router", help="a Zenoh router for devices in client mode (until Ctrl-C)")
    router.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help="endpoint to route on, e.g. tcp/127.0.0.1:7447 (repeatable; default: a free loopback port)")
    router.set_defaults(func=_router)
    tiles = sub.add_parser("tiles", help="one logical array of tiles, each its own dclay serve process, composed "
                                         "by a coordinator with one UI (until Ctrl-C)")
    tiles.add_argument("--grid", default="2x2", help="tiles, ROWSxCOLS (default 2x2)")
    tiles.add_argument("--tile", default="20x20", help="pins of a tile, ROWSxCOLS (default 20x20)")
    tiles.add_argument("--name", default="array", help="the array's name; tiles are NAME-R-C")
    tiles.add_argument("--port", type=int, default=8765, help="HTTP port of the coordinator's UI")
    tiles.add_argument("--endpoint", help="Zenoh endpoint the coordinator listens on (default: a free port)")
    tiles.add_argument("--dead-after-s", type=float, default=0.5,
                       help="a tile silent this long is reported lost (default 0.5 s)")
    tiles.add_argument("--no-spawn", action="store_true", help="do not start the tiles (they run elsewhere)")
    tiles.set_defaults(func=_tiles)
    demo = sub.add_parser("demo", help="the simulated 5x5 device with the browser UI (until Ctrl-C); "
                                       "--scenario runs the scripted scenario instead")
    demo.add_argument("--port", type=int, default=8765, help="port of the UI (default 8765)")
    demo.add_argument("--scenario", action="store_true", help="run the scripted scenario: plots and a recording")
    demo.add_argument("--out", default="out/demo", help="output folder of --scenario (default out/demo)")
    demo.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the twin (default 0)")
    demo.add_argument("--quiet", action="store_true", help="no progress bars (--scenario)")
    demo.set_defaults(func=_demo)
    design = sub.add_parser("design", help="offline design tools that write into the device file")
    design.add_argument("what", choices=["feedforward", "observers", "grid"],
                        help="feedforward: identify eq. 3.15's a1, a2 per pin; observers: PIO and DOB gains; "
                             "grid: a device file for another array size with the same pins")
    design.add_argument("--device", default="gt-5x5", help="device name or .toml path")
    design.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the twin (default 0)")
    design.add_argument("--from", dest="source", default="gt-5x5", help="grid: the device whose pins to use")
    design.add_argument("--rows", type=int, help="grid: rows of the new device")
    design.add_argument("--cols", type=int, help="grid: columns of the new device")
    design.add_argument("--name", help="grid: name of the new device (devices/NAME.toml)")
    design.set_defaults(func=_design)
    from .reproduce import CHAPTERS

    reproduce = sub.add_parser("reproduce", help="reproduce the thesis' experiments: plots, tables, report.md")
    reproduce.add_argument("chapter", nargs="+", choices=sorted(CHAPTERS), metavar="CHAPTER",
                           help=f"one or more of: {', '.join(sorted(CHAPTERS))}")
    reproduce.add_argument("--out", required=True)
    reproduce.add_argument("--quick", action="store_true",
                           help="leave out the longest runs (ch7-surface: the 100x100 refresh, some 2 min)")
    reproduce.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the twins (default 0)")
    reproduce.add_argument("--quiet", action="store_true", help="no progress bars")
    reproduce.set_defaults(func=_reproduce)
    schema = sub.add_parser("schema", help="rewrite the WebSocket schema from the protocol's models")
    schema.set_defaults(func=_schema)
    emulate = sub.add_parser("emulate", help="the twin behind the device protocol on a pseudo-terminal (prints "
                                             "its path) until Ctrl-C, with faults to inject")
    emulate.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal")
    emulate.add_argument("--device", default="gt-5x5", help="device name or .toml path")
    emulate.add_argument("--rows", type=int, help="rows (default: the device file's)")
    emulate.add_argument("--cols", type=int, help="columns (default: the device file's)")
    emulate.add_argument("--seed", type=int, default=0, help="sensor-noise seed")
    emulate.add_argument("--drop-rate", type=float, default=0.0, help="fraction of outgoing frames dropped")
    emulate.add_argument("--corrupt-rate", type=float, default=0.0, help="fraction of outgoing frames with a byte flipped")
    emulate.add_argument("--delay-ms", type=float, default=0.0, help="delay added to every outgoing frame, ms")
    emulate.add_argument("--stall-s", type=float, default=0.0, help="send nothing for this long at the start, s")
    emulate.add_argument("--stuck-pin", type=int, help="a height sensor stuck at its last count (row-major index)")
    emulate.add_argument("--railed-pin", type=int, help="a height sensor at its top rail (row-major index)")
    emulate.add_argument("--pump-lost", action="store_true", help="the pump's pressure lost")
    emulate.add_argument("--dead-row-valve", type=int, help="a row valve that never opens (row index)")
    emulate.add_argument("--dead-column-valve", type=int, help="a column valve that never opens (column index)")
    emulate.set_defaults(func=_emulate)
    budget = sub.add_parser("link-budget", help="bytes per tick of the device protocol and what each link carries")
    budget.add_argument("--sizes", type=int, nargs="+", default=[5, 30, 100], help="square array sizes (default 5 30 100)")
    budget.add_argument("--rate", type=float, default=1000.0, help="ticks per second (default 1000)")
    budget.set_defaults(func=_link_budget)
    chk = sub.add_parser("check", help="check every pin (it moves both ways, its sensor is neither stuck nor "
                                       "railed, its valve and leak within bounds); exit 1 if one fails")
    chk.add_argument("--device", default="gt-5x5", help="a device name or .toml path (its twin), or serial:PATH")
    chk.add_argument("--out", help="also write the report here (.json)")
    _unit_arguments(chk)
    chk.set_defaults(func=_check)
    cal = sub.add_parser("calibrate", help="identify every pin of a device (no hand work) and write a device file "
                                           "with its calibration, which the controllers then run on")
    cal.add_argument("--device", required=True, help="a device name or .toml path (its twin), or serial:PATH")
    cal.add_argument("--out", required=True, help="the calibrated device file to write (.toml); replaced only "
                                                  "once the new one is whole")
    _unit_arguments(cal)
    cal.add_argument("--leak-hold-s", type=float, default=20.0, help="how long every pin is held sealed for the "
                                                                     "leak test, s (default 20)")
    cal.set_defaults(func=_calibrate)
    device = sub.add_parser("device", help="print a device file's parameters (SI units)")
    device.add_argument("name", nargs="?", default="gt-5x5", help="device name or .toml path")
    device.set_defaults(func=_device)
    return parser


def _unit_arguments(parser) -> None:
    """The options that say which unit a calibration or a check runs on."""
    parser.add_argument("--twin", metavar="FILE", help="a device file for the twin alone (a unit off the "
                                                       "controllers' model)")
    parser.add_argument("--twin-set", action="append", metavar="KEY=VALUE",
                        help="change one of the twin's values, e.g. pin.coulomb_friction_n=0.065 (repeatable)")
    parser.add_argument("--file", default="gt-5x5", help="the device file of a serial:PATH device (default gt-5x5)")
    parser.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the twin")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, TypeError, FileNotFoundError) as e:
        print(f"dclay: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
