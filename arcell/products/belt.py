"""Belt-drive family of built-in products: the WRS2018 belt drive unit, its variants and surprise swaps.

One parametric generator (:func:`drive`) builds them all from a :class:`DriveConfig`, in mm, z up:
a base plate; a motor plate and a bearing plate (L brackets, panels in the xz plane at
y in [-5, 0], feet behind them screwed down to the base through washers); a motor behind
the motor plate (boss in the panel hole, two screws through washers from the front); pulleys
(or sprockets) on the front, their grooves in one plane; the output shaft in two flanged
bearings pressed into the bearing plate from both sides, retained by its collar at the back
and a spacer, washer and nut at the front; an idler pulley on a shoulder pin through the
bearing (or motor) plate; and a rubber band (``ring``) around the grooves. Ids are stable
across variants so a surprise-part swap changes exactly one part's mesh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import manifold3d as mf
import numpy as np

from arcell.products.builtin import ALUMINIUM, BRASS, PLASTIC, RUBBER, STEEL, make_part
from arcell.products.geometry import (
    BELT_GAP,
    FIT_CLEARANCE,
    SEGMENTS,
    box,
    cyl,
    frame,
    hex_prism,
    tube,
    union,
)
from arcell.products.model import Catalogue, Part, Product

C = FIT_CLEARANCE
PANEL_T = 5.0  # side plate thickness (panel at y in [-PANEL_T, 0])
FOOT = (-35.0, 11.0)  # foot back edge y, foot top z (base top at z = 6)
BASE_TOP = 6.0


@dataclass(frozen=True)
class DriveConfig:
    """Parameters of a belt/chain drive unit (mm)."""

    name: str = "belt_drive"
    transmission: str = "belt"  # belt | chain
    motor_x: float = -40.0
    output_x: float = 40.0
    axis_z: float = 55.0
    motor_groove_r: float = 15.0
    output_groove_r: float = 15.0
    flange_dr: float = 2.0  # flange radius above the groove bottom
    output_flange_r: float | None = None  # surprise part: a larger flanged output pulley
    output_flange_t: float = 1.5
    idler: tuple[str, float, float, float] | None = ("bearing_plate", 15.0, 85.0, 10.0)  # plate, x, z, groove r
    belt_w: float = 6.0
    belt_t: float = 1.5
    shaft_end: float = 30.0  # front end of the output shaft (y)
    chain_pitch: float = 9.525
    chain_teeth: int = 16
    wires: int = 0  # > 0 adds a terminal block and that many wires with pins (string parts)


def _cs_circle(x: float, z: float, r: float) -> mf.CrossSection:
    # 2D (u, v) = (x, -z) so that extruding along +w and rotating maps w -> +y without a mirror
    return mf.CrossSection.circle(r, SEGMENTS).translate([x, -z])


def _extrude_y(cs: mf.CrossSection, y0: float, y1: float) -> mf.Manifold:
    return mf.Manifold.extrude(cs, y1 - y0).rotate([-90.0, 0.0, 0.0]).translate([0.0, y0, 0.0])


def _hull_circles(circles: list[tuple[float, float, float]]) -> mf.CrossSection:
    return mf.CrossSection.batch_hull([_cs_circle(x, z, r) for x, z, r in circles])


class _Builder:
    def __init__(self, cfg: DriveConfig):
        self.cfg = cfg
        self.parts: list[Part] = []
        self.insertions: list[tuple[str, str]] = []

    def add(self, pid: str, name: str, solid: mf.Manifold, pose: np.ndarray, density: float | None = STEEL,
            mass: float | None = None, deformable: str = "rigid", into: tuple[str, ...] = ()) -> None:
        self.parts.append(make_part(pid, name, pose, world=solid, density=density, mass=mass, deformable=deformable))
        self.insertions += [(pid, f) for f in into]


def _groove_layout(cfg: DriveConfig) -> dict[str, float]:
    """y coordinates shared by every pulley/sprocket: hub, inner flange, groove, outer flange."""
    hub0, hub1 = 5.0, 11.0
    g0 = hub1 + 1.5
    g1 = g0 + cfg.belt_w + 2 * C
    return {"hub0": hub0, "hub1": hub1, "g0": g0, "g1": g1, "f1": g1 + 1.5,
            "belt0": g0 + C, "belt1": g1 - C}


def _pulley(x: float, z: float, groove_r: float, flange_r: float, bore_r: float, hub_r: float,
            lay: dict[str, float], set_screw: bool, flange_t_out: float = 1.5) -> mf.Manifold:
    body = union(
        cyl(hub_r, lay["hub0"], lay["hub1"], "y", (x, z)),
        cyl(flange_r, lay["hub1"], lay["g0"], "y", (x, z)),
        cyl(groove_r, lay["g0"] - 0.5, lay["g1"] + 0.5, "y", (x, z)),
        cyl(flange_r, lay["g1"], lay["g1"] + flange_t_out, "y", (x, z)),
    )
    body = body - cyl(bore_r + C, lay["hub0"] - 1, lay["g1"] + flange_t_out + 1, "y", (x, z))
    if set_screw:
        body = body - cyl(1.5 + C, z, z + hub_r + 1.0, "z", (x, (lay["hub0"] + lay["hub1"]) / 2))
    return body


def _set_screw(b: _Builder, pid: str, host: str, x: float, z: float, shaft_r: float, hub_r: float,
               lay: dict[str, float]) -> None:
    y = (lay["hub0"] + lay["hub1"]) / 2
    z0, z1 = z + shaft_r + C, z + hub_r - 0.5  # tip just off the shaft (contact), top below the hub surface
    b.add(pid, f"M3 set screw of the {host.replace('_', ' ')}", cyl(1.5, z0, z1, "z", (x, y)),
          frame((x, y, z1), "+z"), into=(host,))


def _sprocket(x: float, z: float, R: float, rollers: list[tuple[float, float]], bore_r: float, hub_r: float,
              lay: dict[str, float], roller_r: float, disc: tuple[float, float]) -> mf.Manifold:
    # pockets at every roller near the sprocket: those in the wrap sit in them with fit clearance,
    # those leaving on the spans get room to go (a real tooth profile does the same)
    teeth = cyl(R + 2.5, disc[0], disc[1], "y", (x, z))
    pockets = [cyl(roller_r + C, disc[0] - 1, disc[1] + 1, "y", (px, pz)) for px, pz in rollers
               if math.hypot(px - x, pz - z) < R + 2.5 + roller_r + 1.0]
    teeth = teeth - union(*pockets)
    body = union(cyl(hub_r, lay["hub0"], lay["hub1"], "y", (x, z)),
                 cyl(R - 6.0, lay["hub1"], disc[0] + 0.5, "y", (x, z)), teeth)
    body = body - cyl(bore_r + C, lay["hub0"] - 1, disc[1] + 1, "y", (x, z))
    body = body - cyl(1.5 + C, z, z + hub_r + 1.0, "z", (x, (lay["hub0"] + lay["hub1"]) / 2))
    return body


def _chain_points(cfg: DriveConfig, R: float) -> list[tuple[float, float]]:
    """Roller centres of a chain around two equal sprockets (pitch polygon, closed)."""
    N, p = cfg.chain_teeth, cfg.chain_pitch
    xa, xb, z = cfg.motor_x, cfg.output_x, cfg.axis_z
    m = round((xb - xa) / p)
    pts = []
    for k in range(N // 2 + 1):  # sprocket A from top (90 deg) over the left to the bottom
        th = math.pi / 2 + 2 * math.pi * k / N
        pts.append((xa + R * math.cos(th), z + R * math.sin(th)))
    pts += [(xa + k * p, z - R) for k in range(1, m)]
    for k in range(N // 2 + 1):  # sprocket B from the bottom over the right to the top
        th = -math.pi / 2 + 2 * math.pi * k / N
        pts.append((xb + R * math.cos(th), z + R * math.sin(th)))
    pts += [(xb - k * p, z + R) for k in range(1, m)]
    return pts


def drive(cfg: DriveConfig) -> Product:
    """Build a drive unit from ``cfg``; see the module docstring for the layout."""
    b = _Builder(cfg)
    lay = _groove_layout(cfg)
    xm, xo, za = cfg.motor_x, cfg.output_x, cfg.axis_z
    chain = cfg.transmission == "chain"
    if chain:
        R = cfg.chain_pitch / (2 * math.sin(math.pi / cfg.chain_teeth))
        if abs((xo - xm) / cfg.chain_pitch - round((xo - xm) / cfg.chain_pitch)) > 1e-9 or cfg.chain_teeth % 4:
            raise ValueError("chain drive needs a centre distance of whole pitches and teeth divisible by 4")
        if cfg.idler is not None:
            raise ValueError("chain drive has no idler")
    plates = {"motor_plate": (xm - 35.0, xm + 35.0), "bearing_plate": (xo - 35.0, xo + 35.0)}
    panel_top = 100.0 if cfg.idler is None else max(100.0, cfg.idler[2] + 15.0)

    # -- base plate with tapped holes for the four plate screws
    screw_xy = {f"{pl}_screw_{k + 1}": (x, -22.0) for pl, (x0, x1) in plates.items()
                for k, x in enumerate((x0 + 12.0, x1 - 12.0))}
    base = box(-90.0, 90.0, -45.0, 35.0, 0.0, BASE_TOP)
    base = base - union(*[cyl(2.0 + C, -1.0, BASE_TOP + 1.0, "z", xy) for xy in screw_xy.values()])
    b.add("base_plate", "base plate", base, frame((0.0, -5.0, BASE_TOP / 2)), density=ALUMINIUM)

    # -- side plates (L brackets): holes for boss/bearings, idler pin, motor screws, foot screws
    motor_screw_xz = [(xm - 12.0, za), (xm + 12.0, za)]
    for pl, (x0, x1) in plates.items():
        solid = union(box(x0, x1, FOOT[0], 0.0, BASE_TOP, FOOT[1]), box(x0, x1, -PANEL_T, 0.0, BASE_TOP, panel_top))
        holes = [cyl(2.0 + C, BASE_TOP - 1, FOOT[1] + 1, "z", xy) for k, xy in screw_xy.items() if k.startswith(pl)]
        if pl == "motor_plate":
            holes.append(cyl(6.0 + C, -PANEL_T - 1, 1.0, "y", (xm, za)))
            holes += [cyl(1.5 + C, -PANEL_T - 1, 1.0, "y", xz) for xz in motor_screw_xz]
        else:
            holes.append(cyl(11.0 + C, -PANEL_T - 1, 1.0, "y", (xo, za)))
        if cfg.idler is not None and cfg.idler[0] == pl:
            holes.append(cyl(3.0 + C, -PANEL_T - 1, 1.0, "y", (cfg.idler[1], cfg.idler[2])))
        label = "motor plate (L bracket)" if pl == "motor_plate" else "bearing plate (L bracket)"
        b.add(pl, label, solid - union(*holes), frame(((x0 + x1) / 2, 0.0, BASE_TOP)), density=ALUMINIUM)

    # -- motor behind the motor plate: body, boss in the panel hole, shaft to the front
    motor_shaft_r, motor_shaft_end = 3.0, lay["f1"] + 3.8
    motor = union(cyl(18.0, -PANEL_T - 50.0, -PANEL_T, "y", (xm, za)), cyl(6.0, -PANEL_T - 0.5, -1.0, "y", (xm, za)),
                  cyl(motor_shaft_r, -1.5, motor_shaft_end, "y", (xm, za)))
    motor = motor - union(*[cyl(1.5 + C, -PANEL_T - 8.0, -PANEL_T + 1.0, "y", xz) for xz in motor_screw_xz])
    b.add("motor", "geared DC motor with shaft", motor, frame((xm, -PANEL_T, za), "+y"), density=None, mass=0.25,
          into=("motor_plate",))

    # -- transmission: pulleys and band, or sprockets and chain
    flange_r_m = cfg.motor_groove_r + cfg.flange_dr
    flange_r_o = cfg.output_flange_r or (cfg.output_groove_r + cfg.flange_dr)
    out_shaft_r = 4.0
    if chain:
        disc = (lay["g0"] + 0.7, lay["g1"] - 0.7)  # tooth disc between the inner link plates
        rollers = _chain_points(cfg, R)
        roller_r = 3.0
        b.add("motor_pulley", "motor sprocket", _sprocket(xm, za, R, rollers, motor_shaft_r, 8.0, lay, roller_r, disc),
              frame((xm, lay["hub0"], za), "+y"), density=STEEL)
        b.insertions.append(("motor", "motor_pulley"))
    else:
        b.add("motor_pulley", "motor pulley", _pulley(xm, za, cfg.motor_groove_r, flange_r_m, motor_shaft_r, 8.0, lay, True),
              frame((xm, lay["hub0"], za), "+y"), density=ALUMINIUM)
        b.insertions.append(("motor", "motor_pulley"))
    if chain:
        r0, r1 = lay["belt0"], lay["belt1"]
        link = []
        for (ax, az), (bx, bz) in zip(rollers, rollers[1:] + rollers[:1]):
            for y0, y1 in ((r0 - 1.0, r0), (r1, r1 + 1.0)):
                link.append(mf.Manifold.batch_hull([cyl(4.5, y0, y1, "y", (ax, az)), cyl(4.5, y0, y1, "y", (bx, bz))]))
        link += [cyl(roller_r, r0 - 0.5, r1 + 0.5, "y", xz) for xz in rollers]
        b.add("rubber_band", f"roller chain ({len(rollers)} links)", union(*link),
              frame(((xm + xo) / 2, r0, za), "+y"), density=STEEL, deformable="ring")
    else:
        circles = [(xm, za, cfg.motor_groove_r), (xo, za, cfg.output_groove_r)]
        if cfg.idler is not None:
            circles.append((cfg.idler[1], cfg.idler[2], cfg.idler[3]))
        # circumscribe the groove polygons so the band never cuts a facet, then keep BELT_GAP off them
        k = 1.0 / math.cos(math.pi / SEGMENTS)
        inner = _hull_circles([(x, z, r * k) for x, z, r in circles]).offset(BELT_GAP, mf.JoinType.Round, 2.0, SEGMENTS)
        band = inner.offset(cfg.belt_t, mf.JoinType.Round, 2.0, SEGMENTS) - inner
        name = "rubber band" if cfg.belt_t >= 1.2 else "flat rubber belt"
        b.add("rubber_band", name, _extrude_y(band, lay["belt0"], lay["belt1"]),
              frame(((xm + xo) / 2, lay["belt0"], za), "+y"), density=RUBBER, deformable="ring")

    # -- output side: bearings, shaft, spacer, pulley, washer, nut
    for pid, (fy0, fy1), (by0, by1) in (("bearing_front", (0.0, 1.5), (-2.0, 0.0)),
                                        ("bearing_rear", (-PANEL_T - 1.5, -PANEL_T), (-PANEL_T, -PANEL_T + 2.0))):
        solid = union(cyl(13.0, fy0, fy1, "y", (xo, za)), cyl(11.0, by0, by1, "y", (xo, za)))
        solid = solid - cyl(out_shaft_r + C, -PANEL_T - 3, 3, "y", (xo, za))
        seat = (xo, fy1 if pid == "bearing_front" else fy0, za)
        b.add(pid, f"flanged ball bearing ({pid.split('_')[1]})", solid, frame(seat, "+y" if pid == "bearing_front" else "-y"),
              into=("bearing_plate",))
    collar0, collar1 = -PANEL_T - 1.5 - 3.0, -PANEL_T - 1.5
    shaft = union(cyl(7.0, collar0, collar1, "y", (xo, za)), cyl(out_shaft_r, collar1 - 0.5, cfg.shaft_end, "y", (xo, za)))
    b.add("output_shaft", "output shaft with collar", shaft, frame((xo, collar1, za), "+y"),
          into=("bearing_rear", "bearing_front", "shaft_spacer", "output_pulley", "shaft_washer", "shaft_nut"))
    b.add("shaft_spacer", "shaft spacer", tube(out_shaft_r + C, 7.0, 1.5, lay["hub0"], "y", (xo, za)),
          frame((xo, 1.5, za), "+y"))
    if chain:
        b.add("output_pulley", "output sprocket", _sprocket(xo, za, R, rollers, out_shaft_r, 9.0, lay, roller_r, disc),
              frame((xo, lay["hub0"], za), "+y"), density=STEEL)
        front = disc[1]
    else:
        b.add("output_pulley", "output pulley" if cfg.output_flange_r is None else "output pulley, large flanges",
              _pulley(xo, za, cfg.output_groove_r, flange_r_o, out_shaft_r, 9.0, lay, True, cfg.output_flange_t),
              frame((xo, lay["hub0"], za), "+y"), density=ALUMINIUM)
        front = lay["g1"] + cfg.output_flange_t
    b.add("shaft_washer", "M8 washer", tube(out_shaft_r + C, 8.0, front, front + 1.5, "y", (xo, za)),
          frame((xo, front, za), "+y"))
    nut0 = front + 1.5
    if nut0 + 6.5 + 0.5 > cfg.shaft_end:
        raise ValueError(f"{cfg.name}: output shaft too short for the nut (needs y >= {nut0 + 7.0})")
    nut = hex_prism(13.0, nut0, nut0 + 6.5, "y", (xo, za)) - cyl(out_shaft_r + C, nut0 - 1, nut0 + 7.5, "y", (xo, za))
    b.add("shaft_nut", "M8 nut", nut, frame((xo, nut0, za), "+y"))
    _set_screw(b, "motor_pulley_set_screw", "motor_pulley", xm, za, motor_shaft_r, 8.0, lay)
    _set_screw(b, "output_pulley_set_screw", "output_pulley", xo, za, out_shaft_r, 9.0, lay)

    # -- motor screws through washers and the panel into the motor's front face
    for k, (x, z) in enumerate(motor_screw_xz, 1):
        b.add(f"motor_washer_{k}", "M3 washer", tube(1.5 + C, 3.5, 0.0, 0.8, "y", (x, z)), frame((x, 0.0, z), "+y"))
        screw = union(cyl(2.75, 0.8, 3.8, "y", (x, z)), cyl(1.5, -PANEL_T - 6.0, 0.8, "y", (x, z)))
        b.add(f"motor_screw_{k}", "M3 screw", screw, frame((x, 0.8, z), "+y"),
              into=(f"motor_washer_{k}", "motor_plate", "motor"))

    # -- foot screws through washers into the base
    for pid, (x, y) in screw_xy.items():
        plate = pid.rsplit("_screw_", 1)[0]
        wid = pid.replace("_screw_", "_washer_")
        b.add(wid, "M4 washer", tube(2.0 + C, 4.5, FOOT[1], FOOT[1] + 1.0, "z", (x, y)), frame((x, y, FOOT[1])))
        screw = union(cyl(3.5, FOOT[1] + 1.0, FOOT[1] + 5.0, "z", (x, y)), cyl(2.0, 2.0, FOOT[1] + 1.0, "z", (x, y)))
        b.add(pid, "M4 screw", screw, frame((x, y, FOOT[1] + 1.0)), into=(wid, plate, "base_plate"))

    # -- idler pulley on a shoulder pin through a side plate, nut behind
    if cfg.idler is not None:
        host, ix, iz, igr = cfg.idler
        b.add("idler_spacer", "idler spacer", tube(3.0 + C, 5.0, 0.0, lay["hub0"], "y", (ix, iz)), frame((ix, 0.0, iz), "+y"))
        b.add("idler_pulley", "idler pulley", _pulley(ix, iz, igr, igr + cfg.flange_dr, 3.0, 6.0, lay, False),
              frame((ix, lay["hub0"], iz), "+y"), density=PLASTIC)
        f1 = lay["f1"]
        b.add("idler_front_washer", "M6 washer", tube(3.0 + C, 6.0, f1, f1 + 1.0, "y", (ix, iz)), frame((ix, f1, iz), "+y"))
        pin = union(cyl(5.5, f1 + 1.0, f1 + 4.0, "y", (ix, iz)), cyl(3.0, -PANEL_T - 7.5, f1 + 1.0, "y", (ix, iz)))
        b.add("idler_pin", "idler shoulder pin", pin, frame((ix, f1 + 1.0, iz), "+y"),
              into=("idler_front_washer", "idler_pulley", "idler_spacer", host, "idler_washer", "idler_nut"))
        b.add("idler_washer", "M6 washer", tube(3.0 + C, 6.0, -PANEL_T - 1.5, -PANEL_T, "y", (ix, iz)),
              frame((ix, -PANEL_T, iz), "-y"))
        nut = hex_prism(10.0, -PANEL_T - 6.5, -PANEL_T - 1.5, "y", (ix, iz)) - cyl(3.0 + C, -20, 0, "y", (ix, iz))
        b.add("idler_nut", "M6 nut", nut, frame((ix, -PANEL_T - 1.5, iz), "-y"))

    if cfg.wires:
        _terminal_block(b, cfg)
    if chain:  # same builder, chain names
        ren = {"rubber_band": "chain", "motor_pulley": "motor_sprocket", "output_pulley": "output_sprocket",
               "motor_pulley_set_screw": "motor_sprocket_set_screw",
               "output_pulley_set_screw": "output_sprocket_set_screw"}
        for p in b.parts:
            p.id = ren.get(p.id, p.id)
            p.name = p.name.replace("pulley", "sprocket")
        b.insertions = [(ren.get(m, m), ren.get(f, f)) for m, f in b.insertions]
    return Product(name=cfg.name, parts=b.parts, truth={"insertions": b.insertions, "generator": _config_doc(cfg)})


def _config_doc(cfg: DriveConfig) -> dict:
    """How to regenerate: ``drive(DriveConfig(**params))`` (lengths in mm)."""
    d = {k: getattr(cfg, k) for k in cfg.__dataclass_fields__}
    if d["idler"] is not None:
        d["idler"] = list(d["idler"])
    return {"function": "arcell.products.belt.drive", "units": "mm", "params": d}


def _capsule_path(points: list[tuple[float, float, float]], r: float) -> mf.Manifold:
    segs = []
    for a, c in zip(points, points[1:]):
        segs.append(mf.Manifold.batch_hull([mf.Manifold.sphere(r, 16).translate(list(a)),
                                            mf.Manifold.sphere(r, 16).translate(list(c))]))
    return union(*segs)


def _terminal_block(b: _Builder, cfg: DriveConfig) -> None:
    """Terminal block on the base in front of the unit; wires with pins inserted from above (#3).

    A wire's mesh has two bodies: the rigid pin (its tip) and the cable standing on the pin's
    top face, so relation extraction can tell the tip from the deformable region (§3.4.4).
    """
    x0, x1, y0, y1, h, yh = -24.0, 24.0, 18.0, 32.0, 12.0, 26.0
    top = BASE_TOP + h
    pin_r, pin_len, depth, cable_r = 0.8, 8.0, 10.0, 1.2
    xs = np.linspace(x0 + 8.0, x1 - 8.0, cfg.wires)
    block = box(x0, x1, y0, y1, BASE_TOP, top)
    block = block - union(*[cyl(pin_r + C, top - depth, top + 1.0, "z", (x, yh)) for x in xs])
    b.add("terminal_block", "terminal block", block, frame(((x0 + x1) / 2, (y0 + y1) / 2, BASE_TOP)), density=PLASTIC)
    for k, x in enumerate(xs, 1):
        pin_top = top + 2.5
        pin = cyl(pin_r, top - pin_len + 2.0, pin_top, "z", (x, yh))
        side = -1.0 if x < 0 else 1.0
        c0 = pin_top + cable_r
        path = [(x, yh, c0), (x, yh, top + 8.0), (x + side * 4.0, 33.0, top + 10.0), (x + side * 14.0, 33.5, top + 10.0)]
        cable = union(cyl(cable_r, pin_top, c0, "z", (x, yh)), _capsule_path(path, cable_r))
        b.add(f"wire_{k}", "copper wire with a pin", [pin, cable], frame((x, yh, pin_top)),
              density=BRASS, deformable="string", into=("terminal_block",))


# ---------------------------------------------------------------------------------------------
# registry

BASE = DriveConfig()
VARIANTS: dict[str, tuple[str, DriveConfig]] = {
    "belt_drive": ("33-part WRS2018 belt drive unit (Fig 3.15, #2): plates, motor, pulleys, idler, bearings, screws, rubber band", BASE),
    "belt_drive_wires": ("#3: belt drive plus a terminal block with two wires with pins (string parts)",
                         replace(BASE, name="belt_drive_wires", wires=2)),
    "belt_drive_ratio": ("#4: small motor pulley, large output pulley, idler on the motor plate",
                         replace(BASE, name="belt_drive_ratio", motor_groove_r=10.0, output_groove_r=20.0,
                                 idler=("motor_plate", -15.0, 88.0, 10.0))),
    "flat_belt_drive": ("#6: wide flat rubber belt on two pulleys, no idler",
                        replace(BASE, name="flat_belt_drive", belt_w=12.0, belt_t=1.0, idler=None, shaft_end=36.0)),
    "chain_drive": ("#8: roller chain (ring part) on two 16-tooth sprockets",
                    replace(BASE, name="chain_drive", transmission="chain", motor_x=-42.8625, output_x=42.8625,
                            idler=None)),
    "belt_drive_big_pulley": ("surprise swap of belt_drive: output pulley with large flanges (only its mesh differs)",
                              replace(BASE, name="belt_drive_big_pulley", output_flange_r=22.0)),
    "belt_drive_long_shaft": ("surprise swap of belt_drive: longer output shaft (only its mesh differs)",
                              replace(BASE, name="belt_drive_long_shaft", shaft_end=42.0)),
}


PRODUCTS = Catalogue()
"""The belt-drive family's generators, one per :data:`VARIANTS` entry."""
for _name, (_desc, _cfg) in VARIANTS.items():
    PRODUCTS.register(_name, _desc)(lambda cfg=_cfg: drive(cfg))
