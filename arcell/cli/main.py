"""`arcell`: the cell's command line. Each subcommand lives in its own module of this package.

A subcommand module defines ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> int``. Modules are imported only when their command runs, so
``arcell --help`` stays fast and a broken optional dependency names itself.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "up": ("arcell.cli.up", "bring the whole cell up headless through the supervisor"),
    "products": ("arcell.cli.products", "list, show, export built-in products; `products import FILE|DIR -o DIR` reads CAD"),
    "plan": ("arcell.cli.plan", "plan an assembly sequence from CAD (no ROS needed)"),
    "replan": ("arcell.cli.replan", "call the running sequence planner's ~/replan service"),
    "fix": ("arcell.cli.fix", "plan which part the soft jig fixes, in which posture (no ROS needed)"),
    "record": ("arcell.cli.record", "record a collection session headless as a rosbag2 folder"),
    "bag": ("arcell.cli.bag", "inspect a bag (`bag info BAG`) or rebuild a truncated one (`bag repair BAG`)"),
    "dataset": ("arcell.cli.dataset", "replay a bag through the annotator into a COCO dataset"),
    "collect": ("arcell.cli.collect", "automatic multi-view collection on the rotating stage"),
    "adapt": ("arcell.cli.adapt", "domain-adapt a COCO dataset to a work scene"),
    "train": ("arcell.cli.train", "train the detector, orientation classifier and position regressor"),
    "eval": ("arcell.cli.eval", "evaluate a checkpoint on a COCO dataset"),
    "calibrate": ("arcell.cli.calibrate", "learn a checkpoint's per-class score thresholds on training frames"),
    "bench": ("arcell.cli.bench", "run a benchmark from bench/ (sim, plan, jig, annotate, record, ...)"),
}


def _available() -> dict[str, tuple[str, str]]:
    out = {}
    for name, (module, help_) in COMMANDS.items():
        if importlib.util.find_spec(module) is not None:
            out[name] = (module, help_)
    return out


def build_parser(load: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="arcell", description="Agile reconfigurable assembly cell")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in _available().items():
        p = sub.add_parser(name, help=help_, description=help_)
        if name == load:
            importlib.import_module(module).add_arguments(p)
        else:
            p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    available = _available()
    parser = build_parser(command if command in available else None)
    if command is None or command not in available:
        args = parser.parse_args(argv)  # prints help / the error for unknown commands
        parser.print_help()
        return 0 if command is None else 2
    args = parser.parse_args(argv)
    module = importlib.import_module(available[command][0])
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
