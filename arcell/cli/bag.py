"""`arcell bag info BAG` / `arcell bag repair BAG`: what a rosbag2 folder holds; rebuild one a kill cut short."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "inspect a bag (`bag info BAG`) or rebuild a truncated one (`bag repair BAG`)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=("info", "repair"),
                   help="info: counts, files, gaps; repair: rebuild footer/index/metadata in place")
    p.add_argument("bag", type=Path, help="rosbag2 folder")


def run(args) -> int:
    from arcell.recording.bag import bag_info, repair_bag

    try:
        if args.action == "info":
            info = bag_info(args.bag)
            print(info.describe())
            return 0 if info.readable else 1
        report = repair_bag(args.bag)
    except (OSError, ValueError) as exc:
        print(f"arcell bag {args.action}: {exc}", file=sys.stderr)
        return 2
    if report.closed and not report.messages:
        print("; ".join(report.errors) if report.errors else f"{args.bag}: readable already, left alone")
    else:
        damaged = args.bag.with_name(args.bag.name + ".damaged")
        print(f"{args.bag}: rebuilt with {report.messages} message(s)"
              + (f", {report.skipped} unreadable chunk(s)/message(s) dropped" if report.skipped else "")
              + f"; the original is kept as {damaged}")
    print(bag_info(args.bag).describe())
    return 0
