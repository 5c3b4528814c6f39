"""The ``dclay`` command line.

    dclay run EXPERIMENT [EXPERIMENT ...] --out DIR [--seed N]
    dclay demo [--out DIR]
    dclay reproduce CHAPTER [CHAPTER ...] --out DIR
    dclay design feedforward [--device NAME]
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


def _demo(args) -> int:
    from .demo import run

    run(Path(args.out), seed=args.seed, show_progress=not args.quiet)
    return 0


def _design(args) -> int:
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
        reproduce.get(chapter)(folder, seed=args.seed, show_progress=not args.quiet)
        print(f"reproduce {chapter}: wrote {(folder / 'report.md').resolve()}")
    return 0


def _device(args) -> int:
    print(json.dumps(load_device(args.name), indent=2))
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
    demo = sub.add_parser("demo", help="a scripted scenario on the simulated device; writes plots and a recording")
    demo.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--quiet", action="store_true")
    demo.set_defaults(func=_demo)
    design = sub.add_parser("design", help="offline design tools that write into the device file")
    design.add_argument("what", choices=["feedforward", "observers"],
                        help="feedforward: identify eq. 3.15's a1, a2 per pin; observers: PIO and DOB gains")
    design.add_argument("--device", default="gt-5x5", help="device name or .toml path")
    design.add_argument("--seed", type=int, default=0)
    design.set_defaults(func=_design)
    from .reproduce import CHAPTERS

    reproduce = sub.add_parser("reproduce", help="reproduce the thesis' experiments: plots, tables, report.md")
    reproduce.add_argument("chapter", nargs="+", choices=sorted(CHAPTERS), metavar="CHAPTER",
                           help=f"one or more of: {', '.join(sorted(CHAPTERS))}")
    reproduce.add_argument("--out", required=True)
    reproduce.add_argument("--seed", type=int, default=0)
    reproduce.add_argument("--quiet", action="store_true")
    reproduce.set_defaults(func=_reproduce)
    device = sub.add_parser("device", help="print a device file's parameters (SI units)")
    device.add_argument("name", nargs="?", default="gt-5x5", help="device name or .toml path")
    device.set_defaults(func=_device)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, TypeError, FileNotFoundError) as e:
        print(f"dclay: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
