"""`arcell products`: list the built-in products, export one as a folder, import a scene file."""

from __future__ import annotations

import argparse
import sys

HELP = "list built-in products; `products export NAME DIR` writes one; `products import FILE|DIR -o DIR` reads CAD"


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
    im = sub.add_parser("import", help="read a STEP assembly, GLB/OBJ scene or folder of meshes (+ poses.yaml) "
                                       "into a product folder, repairing meshes")
    im.add_argument("src", help="a .step/.stp file, a .glb/.gltf/.obj scene, or a folder of one mesh per part")
    im.add_argument("-o", "--out", required=True, help="product folder to write (created)")
    im.add_argument("--units", choices=("mm", "m"), help="units of unit-less files (STL/OBJ/PLY; default mm); "
                                                         "STEP carries its own, glTF is metres")
    im.add_argument("--tolerance", type=float, default=0.02, metavar="MM",
                    help="STEP tessellation: largest chord deviation in mm (default 0.02)")
    im.add_argument("--angular", type=float, default=0.2, metavar="RAD",
                    help="STEP tessellation: largest angle between facets in radians (default 0.2)")
    im.add_argument("--max-repair-volume", type=float, default=1.0, metavar="PCT",
                    help="refuse a repair that changes a part's volume by more than PCT %% (default 1)")
    im.add_argument("--write-units", choices=("mm", "m"), default="mm", help="units of the written product folder")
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
        if action == "import":
            return _import(args)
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
    except (ProductError, ValueError) as e:
        print(f"arcell products: {e}", file=sys.stderr)
        return 1
    print(f"arcell products: unknown action {action!r}", file=sys.stderr)
    return 2


class _Bar:
    """A progress line on stderr for files with many solids or of several MB."""

    def __init__(self, size: int):
        import time

        self.t0 = time.perf_counter()
        self.size = size
        self.shown = False

    def __call__(self, what: str, done: int, total: int) -> None:
        import time

        if what == "read":
            if done == 0 and self.size > 1 << 20:
                print(f"reading {self.size / 2**20:.1f} MB of STEP ...", file=sys.stderr, flush=True)
            return
        if total < 10 and self.size <= 1 << 20:
            return
        width = 30
        k = int(width * done / total)
        end = "\n" if done == total else ""
        print(f"\rtessellating [{'#' * k}{'.' * (width - k)}] {done}/{total} solids "
              f"{time.perf_counter() - self.t0:5.1f} s", end=end, file=sys.stderr, flush=True)


def _import(args) -> int:
    from pathlib import Path

    from arcell.products import save_product
    from arcell.products.cad import import_cad
    from arcell.products.repair import RepairParams

    src = Path(args.src)
    size = src.stat().st_size if src.is_file() else 0
    product = import_cad(src, units=args.units, tolerance_mm=args.tolerance, angular_rad=args.angular,
                         repair=RepairParams(max_volume_change_pct=args.max_repair_volume), progress=_Bar(size))
    yml = save_product(product, args.out, units=args.write_units)
    print(f"imported {src} -> {yml}: {len(product.parts)} parts")
    for p in product.parts:
        rep = product.repairs.get(p.id)
        xyz = ", ".join(f"{v * 1e3:.2f}" for v in p.pose[:3, 3])
        print(f"  {p.id:<24} {len(p.mesh.faces):6d} triangles at ({xyz}) mm  {p.deformable:<6} "
              f"{rep.summary() if rep is not None else ''}")
        for h in (rep.holes if rep is not None else []):
            at = ", ".join(f"{v:.2f}" for v in h["at_mm"])
            print(f"      hole of {h['edges']} edges, {h['area_mm2']:.3g} mm^2 at ({at}) mm closed")
    return 0
