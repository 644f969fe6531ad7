"""`arcell bench NAME [ARGS...]`: run bench/NAME.py (its ``main(argv) -> int``); `all` runs each."""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

HELP = "run a benchmark"
BENCH_DIR = Path(__file__).resolve().parents[2] / "bench"


def available() -> list[str]:
    return sorted(p.stem for p in BENCH_DIR.glob("*.py") if not p.stem.startswith("_"))


def add_arguments(p) -> None:
    p.add_argument("name", help=f"one of: all, {', '.join(available())}")
    p.add_argument("args", nargs=argparse.REMAINDER, help="passed to the benchmark (e.g. --renderer egl)")


def _load(name: str):
    path = BENCH_DIR / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"arcell_bench_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def run(args) -> int:
    names = available() if args.name == "all" else [args.name]
    rc = 0
    for name in names:
        if name not in available():
            print(f"unknown benchmark {name!r}; one of: {', '.join(available())}", file=sys.stderr)
            return 2
        print(f"== bench {name}", flush=True)
        rc |= int(_load(name).main(list(args.args)) or 0)
    return rc
