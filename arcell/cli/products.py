"""`arcell products`: list the built-in products, export one as a folder, import a scene file."""

from __future__ import annotations

import argparse
import sys

HELP = "list built-in products; `products export NAME DIR` writes one"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION")
    sub.add_parser("list", help="list built-in products with part counts (the default)")
    ex = sub.add_parser("export", help="write a product (built-in, folder or scene) as a product folder")
    ex.add_argument("name", help="built-in name, product folder or scene file")
    ex.add_argument("dir", help="output folder (created)")
    ex.add_argument("--units", choices=("mm", "m"), default="mm", help="units written to product.yaml and meshes")
    ex.add_argument("--pose-format", choices=("matrix", "xyz_rpy"), default="matrix")
    ex.add_argument("--scene-units", choices=("mm", "m"), default="m", help="units of the numbers in a scene file")
    ex.add_argument("--glb", action="store_true", help="also write the assembled scene as DIR/assembly.glb")
    sh = sub.add_parser("show", help="print a product's parts and ground truth")
    sh.add_argument("name", help="built-in name, product folder or scene file")
    sh.add_argument("--scene-units", choices=("mm", "m"), default="m")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from arcell.products import ProductError, load_product, save_product, save_scene
    from arcell.products.registry import builtin_product, describe, list_products

    action = getattr(args, "action", None) or "list"
    try:
        if action == "list":
            names = list_products()
            width = max(len(n) for n in names)
            print(f"{'name':<{width}}  parts  description")
            for n in names:
                p = builtin_product(n)
                kinds = sorted({q.deformable for q in p.parts} - {"rigid"})
                extra = f" [{', '.join(kinds)}]" if kinds else ""
                print(f"{n:<{width}}  {len(p.parts):5d}  {describe(n)}{extra}")
            return 0
        product = load_product(args.name, units=args.scene_units)
        if action == "export":
            yml = save_product(product, args.dir, units=args.units, pose_format=args.pose_format)
            if args.glb:
                save_scene(product, Path(args.dir) / "assembly.glb")
            print(f"wrote {yml} ({len(product.parts)} parts, {args.units})")
            return 0
        if action == "show":
            print(f"{product.name}: {len(product.parts)} parts")
            for q in product.parts:
                xyz = ", ".join(f"{v * 1e3:.2f}" for v in q.pose[:3, 3])
                print(f"  {q.id:<28} {q.deformable:<6} {q.resolved_mass * 1e3:9.2f} g  at ({xyz}) mm  {q.name}")
            for key, val in product.truth.items():
                if isinstance(val, list):
                    print(f"  truth {key}: {len(val)}: " + ", ".join("->".join(pair) for pair in val))
            return 0
    except ProductError as e:
        print(f"arcell products: {e}", file=sys.stderr)
        return 1
    print(f"arcell products: unknown action {action!r}", file=sys.stderr)
    return 2
