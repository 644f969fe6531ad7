"""Real-CAD sample assemblies made in code with build123d, written as STEP (tests, `arcell bench cad`).

Modelled as CAD usually is, at nominal size, so the assembled pose has interference fits:
a bolt in a tapped hole (bolt at its nominal 5 mm, the hole at the 4.2 mm tap drill: a thread),
a pulley pressed on a keyed shaft, a snap ring in a groove, a bearing pressed into a housing.
Millimetres, z up; every part is built about its own origin and placed by its STEP location.
Each ``make_*`` returns the build123d Compound; :func:`write_step` writes it.

``HAND_ORDERS`` gives, per sample, an assembly order derived by hand and the precedences every
feasible order must keep (``(a, b)``: a before b).
"""

from __future__ import annotations

from pathlib import Path


def _b3d():
    try:
        import build123d
    except ImportError:
        raise ImportError("the CAD samples need build123d: pip install build123d") from None
    return build123d


def _place(shape, xyz, label: str):
    b = _b3d()
    shape.label = label
    shape.location = b.Location(tuple(float(v) for v in xyz))
    return shape


def _cyl(r: float, h: float):
    b = _b3d()
    return b.Cylinder(r, h, align=(b.Align.CENTER, b.Align.CENTER, b.Align.MIN))


def _box(x: float, y: float, z: float):
    b = _b3d()
    return b.Box(x, y, z, align=(b.Align.CENTER, b.Align.CENTER, b.Align.MIN))


def bolt(shank_r: float = 2.5, shank_h: float = 10.0, head_r: float = 4.0, head_h: float = 4.0):
    """Shank from z = 0 up, head on top."""
    b = _b3d()
    return _cyl(shank_r, shank_h) + b.Pos(0, 0, shank_h) * _cyl(head_r, head_h)


def washer(r_in: float = 2.65, r_out: float = 5.0, t: float = 1.0):
    return _cyl(r_out, t) - _cyl(r_in, t)


def make_bolt_tapped():
    """Block with a blind M5 tapped hole (4.2 mm tap drill, 12 deep), a washer, an M5 bolt at nominal 5 mm."""
    b = _b3d()
    block = _box(30, 30, 15) - b.Pos(0, 0, 3) * _cyl(2.1, 12)
    return b.Compound(label="bolt_tapped", children=[
        _place(block, (0, 0, 0), "block"),
        _place(washer(), (0, 0, 15), "washer"),
        _place(bolt(shank_h=10.0), (0, 0, 6), "bolt"),
    ])


def make_keyed_pulley():
    """Shaft (8 mm) with a closed keyseat, a key, a pulley whose 7.98 mm bore is pressed on the shaft."""
    b = _b3d()
    shaft = _cyl(4.0, 40) - b.Pos(4.0, 0, 20) * _box(3.0, 3.0, 15)  # seat: x in [2.5, 5.5] cut to r 4
    key = _box(3.0, 3.0, 15)  # x in [-1.5, 1.5] about its origin
    hub = _cyl(15.0, 12) - _cyl(3.99, 12) - b.Pos(4.35, 0, 0) * _box(3.7, 3.4, 12)  # keyway to x = 6.2
    return b.Compound(label="keyed_pulley", children=[
        _place(shaft, (0, 0, 0), "shaft"),
        _place(key, (4.0, 0, 20), "key"),
        _place(hub, (0, 0, 22), "pulley"),
    ])


def make_snap_ring():
    """Stepped shaft (14 / 10 mm), a washer on the shoulder, a snap ring (9.4 mm) in a 9.6 mm groove."""
    b = _b3d()
    shaft = _cyl(7.0, 10) + b.Pos(0, 0, 10) * _cyl(5.0, 20)
    shaft = shaft - b.Pos(0, 0, 12) * (_cyl(6.0, 1) - _cyl(4.8, 1))  # the groove, z 12..13
    return b.Compound(label="snap_ring", children=[
        _place(shaft, (0, 0, 0), "shaft"),
        _place(washer(5.1, 9.0, 2.0), (0, 0, 10), "washer"),
        _place(_cyl(7.0, 1.0) - _cyl(4.7, 1.0), (0, 0, 12), "snap_ring"),
    ])


def housing():
    """40 x 40 x 12 block: a 22 mm bearing seat 7 deep from the top on a 14 mm through hole (the shoulder)."""
    b = _b3d()
    return _box(40, 40, 12) - b.Pos(0, 0, 5) * _cyl(11.0, 7) - _cyl(7.0, 5)


def bearing():
    """22.02 mm outside (pressed into a 22 mm seat), 8 mm bore, 7 wide."""
    return _cyl(11.01, 7) - _cyl(4.0, 7)


def stepped_shaft(length: float = 25.0, collar_at: float = 17.0):
    """8 mm shaft with a 12 mm collar, 2 long, at ``collar_at`` (it rests on the bearing's inner ring)."""
    b = _b3d()
    return _cyl(4.0, length) + b.Pos(0, 0, collar_at) * _cyl(6.0, 2)


def make_bearing_housing():
    """Housing, a bearing pressed into its seat, a collared shaft through the bearing."""
    b = _b3d()
    return b.Compound(label="bearing_housing", children=[
        _place(housing(), (0, 0, 0), "housing"),
        _place(bearing(), (0, 0, 5), "bearing"),
        _place(stepped_shaft(), (0, 0, -5), "shaft"),
    ])


def make_bolted_plate(n_bolts: int = 10, n_units: int = 3):
    """A larger assembly: a plate with ``n_bolts`` tapped holes (washer + bolt each) and ``n_units``
    bearing units (housing, pressed bearing, shaft) standing on it: 1 + 2 n_bolts + 3 n_units parts."""
    b = _b3d()
    length = max(20.0 * n_bolts / 2 + 10, 50.0 * n_units + 10)
    plate = _box(length, 90, 10)
    xs = [-length / 2 + 10 + 20 * k for k in range(n_bolts // 2 + n_bolts % 2)]
    holes = [(x, y) for x in xs for y in (-38.0, 38.0)][:n_bolts]
    for x, y in holes:
        plate = plate - b.Pos(x, y, 0) * _cyl(2.1, 10)
    children = [_place(plate, (0, 0, 0), "plate")]
    for k, (x, y) in enumerate(holes, 1):
        children.append(_place(washer(), (x, y, 10), f"washer_{k}"))
        children.append(_place(bolt(shank_h=9.0), (x, y, 2), f"bolt_{k}"))
    ux = [-50.0 * (n_units - 1) / 2 + 50.0 * k for k in range(n_units)]
    for k, x in enumerate(ux, 1):
        children.append(_place(housing(), (x, 0, 10), f"housing_{k}"))
        children.append(_place(bearing(), (x, 0, 15), f"bearing_{k}"))
        children.append(_place(stepped_shaft(18.0, 10.0), (x, 0, 12), f"shaft_{k}"))
    return b.Compound(label="bolted_plate", children=children)


SAMPLES = {
    "bolt_tapped": make_bolt_tapped,
    "keyed_pulley": make_keyed_pulley,
    "snap_ring": make_snap_ring,
    "bearing_housing": make_bearing_housing,
}

HAND_ORDERS = {
    # order derived by hand; precedences any feasible order keeps; the fit part's axis
    "bolt_tapped": {"order": ["block", "washer", "bolt"], "before": [("washer", "bolt")],
                    "fits": {("block", "bolt"): "thread"}},
    "keyed_pulley": {"order": ["shaft", "key", "pulley"], "before": [("key", "pulley"), ("shaft", "pulley")],
                     "fits": {("shaft", "pulley"): "press"}},
    "snap_ring": {"order": ["shaft", "washer", "snap_ring"], "before": [("shaft", "snap_ring"), ("washer", "snap_ring")],
                  "fits": {("shaft", "snap_ring"): "snap"}},
    "bearing_housing": {"order": ["housing", "bearing", "shaft"], "before": [("bearing", "shaft")],
                        "fits": {("housing", "bearing"): "press"}},
}


def write_step(compound, path: str | Path) -> Path:
    """Write a sample (or any build123d Compound) as a STEP assembly in millimetres."""
    b = _b3d()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not b.export_step(compound, str(path), unit=b.Unit.MM):
        raise RuntimeError(f"build123d could not write {path}")
    return path
