"""Built-in parametric products and their registry (ground-truth insertions exact as constructed).

Each generator builds its parts in millimetres with manifold3d booleans, in a part-local
frame, and returns a :class:`Product` in metres and kilograms. ``truth['insertions']`` lists
(male_id, female_id) pairs; the small products also carry ``truth['contacts']`` (unordered
pairs in contact in the assembled pose). The geometric contact convention (coincident planar
seats, 0.1 mm radial fit clearance, >= 0.5 mm elsewhere) is documented in
:mod:`arcell.products.geometry`.

Ground-truth insertion rule: male i is inserted into female j iff i passes into a hole of j
(through or blind, round or radial) and touches j's hole wall there (fit clearance). A shaft
that only passes through a plate inside a bearing is inserted into the bearing, not the plate;
a screw is inserted into its washer, the clamped part and the tapped part; ``ring`` parts
(belt, chain) are neither male nor female; ``string`` parts (wires) are male through their pins.
Every truth pair is in contact; the tests check that on the meshes.
"""

from __future__ import annotations

import manifold3d as mf
import numpy as np
import trimesh

from arcell.frames import translation
from arcell.products.geometry import (
    FIT_CLEARANCE,
    box,
    cyl,
    frame,
    localize,
    to_trimesh,
    union,
)
from arcell.products.model import Catalogue, Part, Product, copy_product

STEEL = 7850.0
ALUMINIUM = 2700.0
BRASS = 8500.0
RUBBER = 1100.0
PLASTIC = 1200.0

C = FIT_CLEARANCE


PRODUCTS = Catalogue()
"""This module's generators (arcell.products.registry lists them with the belt-drive family)."""
register = PRODUCTS.register


# ---------------------------------------------------------------------------------------------
# part construction


def make_part(pid: str, name: str, pose_mm: np.ndarray, *, world: mf.Manifold | list[mf.Manifold] | None = None,
              local: mf.Manifold | list[mf.Manifold] | None = None, deformable: str = "rigid",
              density: float | None = ALUMINIUM, mass: float | None = None) -> Part:
    """A Part from a solid given in the product frame (``world``) or the part frame (``local``), mm.

    A list of solids makes one mesh of separate bodies (a wire's pin and cable), not fused.
    """
    T = np.asarray(pose_mm, dtype=np.float64)
    if (world is None) == (local is None):
        raise ValueError("give exactly one of world= or local=")
    given = local if local is not None else world
    solids = given if isinstance(given, list) else [given]
    if local is None:
        solids = [localize(s, T) for s in solids]
    meshes = [to_trimesh(s) for s in solids]
    mesh = meshes[0] if len(meshes) == 1 else trimesh.util.concatenate(meshes)
    if not mesh.is_watertight:
        raise ValueError(f"generator bug: part {pid!r} is not watertight")
    pose = T.copy()
    pose[:3, 3] *= 1e-3
    return Part(id=pid, name=name, mesh=mesh, pose=pose, deformable=deformable, density=density, mass=mass)


def screw_local(shank_r: float, shank_len: float, head_r: float, head_h: float,
                hex_head: bool = False) -> mf.Manifold:
    """Screw along local +z: seat (underside of head) at z=0, head above, shank below to -shank_len."""
    from arcell.products.geometry import hex_prism

    head = hex_prism(2 * head_r, 0.0, head_h) if hex_head else cyl(head_r, 0.0, head_h)
    return union(head, cyl(shank_r, -shank_len, 0.0))


# ---------------------------------------------------------------------------------------------
# motor, plate, bolts (Fig 4.3)


@register("motor_plate_bolts", "3 parts of Fig 4.3: motor under a plate, bolts from above through the plate into the motor")
def motor_plate_bolts(motor_r: float = 18.0, motor_len: float = 50.0, plate_t: float = 5.0,
                      bolt_pitch: float = 12.0) -> Product:
    """Motor (shaft up, +z) under a plate; two M3 bolts (one part) through the plate into the motor.

    Frame: z up, the motor's top face at z = 0, the plate on it (z in [0, plate_t]).
    Gives Fig 4.3 (b) contacts {motor-plate, bolts-motor, bolts-plate} and (c): only
    motor +z, plate -z (onto the motor), plate +z (over the bolts), bolts -z are free.
    """
    boss_r, boss_h, shaft_r, shaft_len = 6.0, 2.0, 3.0, 20.0
    bolt_r, head_r, head_h, bolt_len, hole_depth = 1.5, 2.75, 3.0, 11.0, 8.0
    holes_xy = [(-bolt_pitch, 0.0), (bolt_pitch, 0.0)]

    motor = union(cyl(motor_r, -motor_len, 0.0), cyl(boss_r, 0.0, boss_h), cyl(shaft_r, boss_h, shaft_len))
    for xy in holes_xy:  # tapped holes M3 (thread modelled as a plain bore with fit clearance)
        motor = motor - cyl(bolt_r + C, -hole_depth, 1.0, "z", xy)
    plate = box(-30.0, 30.0, -30.0, 30.0, 0.0, plate_t) - cyl(boss_r + C, -1.0, plate_t + 1.0)
    for xy in holes_xy:
        plate = plate - cyl(bolt_r + C, -1.0, plate_t + 1.0, "z", xy)
    # the bolts' seat is the plate's top face; shanks reach 6 mm into the motor (holes are 8 deep)
    bolts = union(*[
        union(cyl(head_r, plate_t, plate_t + head_h, "z", xy), cyl(bolt_r, plate_t - bolt_len, plate_t, "z", xy))
        for xy in holes_xy
    ])
    parts = [
        make_part("motor", "geared DC motor with shaft", translation((0, 0, -motor_len / 2)), world=motor,
                  density=None, mass=0.25),
        make_part("plate", "motor mounting plate", translation((0, 0, plate_t / 2)), world=plate, density=ALUMINIUM),
        make_part("bolts", "two M3 bolts", translation((0, 0, plate_t)), world=bolts, density=STEEL),
    ]
    truth = {
        "insertions": [("motor", "plate"), ("bolts", "plate"), ("bolts", "motor")],
        "contacts": [("motor", "plate"), ("bolts", "motor"), ("bolts", "plate")],
        # Fig 4.3 (c): free[dir] = (moving part, part in place) pairs that are interference-free
        "interference_free": {
            "+x": [], "-x": [], "+y": [], "-y": [],
            "+z": [("motor", "plate"), ("motor", "bolts"), ("plate", "bolts")],
            "-z": [("plate", "motor"), ("bolts", "motor"), ("bolts", "plate")],
        },
    }
    return Product(name="motor_plate_bolts", parts=parts, truth=truth)


# ---------------------------------------------------------------------------------------------
# case study 1 (Fig 3.1, Fig 3.13)


@register("case_study_1", "5 parts of §3.6.2 / Fig 3.1: cross-pinned bolt through two plates into a block")
def case_study_1(plate_t: float = 5.0, block_h: float = 30.0, bolt_r: float = 4.0, pin_r: float = 2.0,
                 pin_extra: float = 6.0, name: str = "case_study_1") -> Product:
    """Bolt (p1) through plates p2, p3 into block p5; pin p4 through p5's cross hole and p1's.

    Axes as in Table 3.2: the bolt's axis is y (it comes down along -y), the pin's is z, the
    plates stack along y: p5 y in [0, block_h], p3 on it, p2 on p3. Every contact of the bolt
    and the pin is cylindrical only (the bolt head sits 1 mm above p2, the bolt tip 2 mm above
    the bottom of p5, the pin is headless) so each gives C = 8; the stacked faces give C = 5:
    the bolt last into p2, p3, p5 has CSTD 24 (Fig 3.1), the plan's maximum CSTD is 16.
    """
    W, D = 60.0, 40.0  # plate extent in x and z
    y3, y2, ytop = block_h, block_h + plate_t, block_h + 2 * plate_t
    cross_y = 10.0  # off the block's hole centre so a box at that centre meets only the bolt
    head_r, head_h, head_gap, tip_gap = 7.0, 5.0, 1.0, 2.0
    pin_len = D + pin_extra

    bolt = union(cyl(bolt_r, tip_gap, ytop, "y"), cyl(head_r, ytop + head_gap, ytop + head_gap + head_h, "y"),
                 cyl(bolt_r, ytop - 0.5, ytop + head_gap + 0.5, "y"))
    bolt = bolt - cyl(pin_r + C, -bolt_r - 1, bolt_r + 1, "z", (0.0, cross_y))
    hole = cyl(bolt_r + C, -1.0, ytop + 1.0, "y")
    p2 = box(-W / 2, W / 2, y2, ytop, -D / 2, D / 2) - hole
    p3 = box(-W / 2, W / 2, y3, y2, -D / 2, D / 2) - hole
    p5 = box(-20.0, 20.0, 0.0, block_h, -D / 2, D / 2) - hole - cyl(pin_r + C, -D, D, "z", (0.0, cross_y))
    pin = cyl(pin_r, -pin_len / 2, pin_len / 2, "z", (0.0, cross_y))
    parts = [
        make_part("p1", "bolt with a cross hole", frame((0, ytop, 0), "+y"), world=bolt, density=STEEL),
        make_part("p2", "upper plate", translation((0, (y2 + ytop) / 2, 0)), world=p2),
        make_part("p3", "lower plate", translation((0, (y3 + y2) / 2, 0)), world=p3),
        make_part("p4", "cross pin", frame((0, cross_y, 0), "+z"), world=pin, density=STEEL),
        make_part("p5", "block with two holes", translation((0, block_h / 2, 0)), world=p5),
    ]
    truth = {
        "insertions": [("p1", "p2"), ("p1", "p3"), ("p1", "p5"), ("p4", "p1"), ("p4", "p5")],
        "contacts": [("p1", "p2"), ("p1", "p3"), ("p1", "p5"), ("p2", "p3"), ("p3", "p5"),
                     ("p4", "p1"), ("p4", "p5")],
        # Eq 3.1 per contact: cylindrical fit 8, planar seat 5
        "degree_of_constraint": {"p1-p2": 8, "p1-p3": 8, "p1-p5": 8, "p2-p3": 5, "p3-p5": 5,
                                 "p1-p4": 8, "p4-p5": 8},
    }
    return Product(name=name, parts=parts, truth=truth)


@register("case_study_1_long_pin", "surprise swap of case_study_1: a longer cross pin p4 (only its mesh differs)")
def case_study_1_long_pin() -> Product:
    return case_study_1(pin_extra=16.0, name="case_study_1_long_pin")


# ---------------------------------------------------------------------------------------------
# derived products (scaling studies, sub-assemblies)


def replicate(product: Product, copies: int, pitch: float = 0.25, axis: int = 1) -> Product:
    """``copies`` side-by-side copies of ``product`` (pitch metres apart along ``axis``), e.g. 2 x 33 = 66 parts.

    Copy k > 1 suffixes ids with ``@k``; truth pairs are replicated with them.
    """
    if copies < 1:
        raise ValueError(f"copies must be >= 1, got {copies}")
    parts, truth_ins = [], []
    for k in range(copies):
        sfx = "" if k == 0 else f"@{k + 1}"
        for q in product.parts:
            pose = q.pose.copy()
            pose[axis, 3] += k * pitch
            parts.append(Part(id=q.id + sfx, name=q.name, mesh=q.mesh.copy(), pose=pose, deformable=q.deformable,
                              density=q.density, mass=q.mass))
        truth_ins += [(m + sfx, f + sfx) for m, f in product.truth.get("insertions", [])]
    return Product(name=f"{product.name}_x{copies}", parts=parts, truth={"insertions": truth_ins})


def subset(product: Product, ids: list[str]) -> Product:
    """The parts ``ids`` of ``product`` (a sub-assembly), truth pairs restricted to them."""
    keep = set(ids)
    missing = keep - set(product.ids)
    if missing:
        raise KeyError(f"product {product.name!r} has no parts {sorted(missing)}")
    parts = [q for q in copy_product(product).parts if q.id in keep]
    ins = [(m, f) for m, f in product.truth.get("insertions", []) if m in keep and f in keep]
    return Product(name=f"{product.name}_subset{len(parts)}", parts=parts, truth={"insertions": ins})
