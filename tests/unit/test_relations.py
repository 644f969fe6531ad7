"""Relation extraction (§3.4) on hand-made solids: sweeps, insertion, Eq 3.1, cache, bad input."""

from __future__ import annotations

import manifold3d as mf
import numpy as np
import pytest
import trimesh

from arcell.frames import DIRECTIONS, opposite
from arcell.planning.relations import (
    ProductError,
    RelationCache,
    Tolerances,
    _part_boxes,
    constraint_free,
    extract_relations,
    ray_bytes,
)
from arcell.products.model import Part, Product


def _mesh(m: mf.Manifold) -> trimesh.Trimesh:
    out = m.to_mesh()
    return trimesh.Trimesh(np.asarray(out.vert_properties)[:, :3] * 1e-3, np.asarray(out.tri_verts), process=True)


def _box(x0, x1, y0, y1, z0, z1):
    return mf.Manifold.cube([x1 - x0, y1 - y0, z1 - z0]).translate([x0, y0, z0])


def _cyl(r, z0, z1, x=0.0, y=0.0):
    return mf.Manifold.cylinder(z1 - z0, r, r, 48).translate([x, y, z0])


def _part(pid, m, kind="rigid"):
    return Part(id=pid, name=pid, mesh=_mesh(m), pose=np.eye(4), deformable=kind)


def peg_block_plate() -> Product:
    """Block with a through hole (z), a peg in it standing out 5 mm, a plate on the block beside the peg."""
    block = _box(-10, 10, -10, 10, 0, 10) - _cyl(3.1, -1, 11)
    peg = _cyl(3.0, 0, 15)
    plate = _box(4, 10, -10, 10, 10, 12)
    return Product("peg", [_part("block", block), _part("peg", peg), _part("plate", plate)])


@pytest.fixture(scope="module")
def peg_rel():
    return extract_relations(peg_block_plate())


def test_peg_in_through_hole_sweeps(peg_rel):
    R = peg_rel
    # the peg comes down from above or up from below through the hole; never sideways
    assert R.free("-z", "peg", "block") and R.free("+z", "peg", "block")
    for d in ("+x", "-x", "+y", "-y"):
        assert not R.free(d, "peg", "block")
    # the plate lands on the block from above only
    assert R.free("-z", "plate", "block") and not R.free("+z", "plate", "block")
    # the plate right of the peg (1 mm gap): arriving from the left (+x) would run through it
    assert R.free("-x", "plate", "peg") and not R.free("+x", "plate", "peg")


def test_transposition_symmetry_and_diagonal(peg_rel):
    R = peg_rel
    for d in DIRECTIONS:
        assert np.array_equal(R.M[d], R.M[opposite(d)].T)
        assert not R.M[d].diagonal().any()


def test_insertion_and_degree_of_constraint(peg_rel):
    R = peg_rel
    assert R.insertions() == [("peg", "block")]
    b, p, q = (R.index(k) for k in ("block", "peg", "plate"))
    assert R.C[p, b] == 8  # cylindrical fit: ±x, ±y, ±θx, ±θy
    assert R.C[q, b] == 5  # planar seat: one translation, two rotations each way
    assert R.C[q, p] == 0  # 0.9 mm apart: no contact
    assert np.array_equal(R.C, R.C.T)


def test_constraint_free_plane_by_hand():
    # a square of contact points on i's bottom face (outward normal -z)
    g = np.linspace(-1e-3, 1e-3, 9)
    P = np.array([(x, y, 0.0) for x in g for y in g])
    N = np.tile([0.0, 0.0, -1.0], (len(P), 1))
    F = constraint_free(P, N, np.ones(len(P)), Tolerances())
    # +x -x +y -y +z -z | +θx -θx +θy -θy +θz -θz
    assert F.tolist() == [1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 1, 1]


def test_touching_side_by_side_is_not_blocked():
    a = _box(0, 10, 0, 10, 0, 10)
    b = _box(10, 20, 0, 10, 0, 10)
    R = extract_relations(Product("side", [_part("a", a), _part("b", b)]))
    for d in ("+y", "-y", "+z", "-z", "+x"):  # sliding along the shared face, or arriving from -x
        assert R.free(d, "a", "b"), d
    assert not R.free("-x", "a", "b")  # coming from +x it would pass through b
    assert R.C[0, 1] == 5


def test_cache_recomputes_only_changed_pairs():
    cache = RelationCache()
    prod = peg_block_plate()
    R1 = extract_relations(prod, cache=cache)
    assert R1.stats["pairs_computed"] == 3
    again = extract_relations(prod, cache=cache)
    assert again.stats["pairs_computed"] == 0 and again.stats["parts_rasterised"] == 0
    prod.parts[2] = _part("plate", _box(4, 10, -10, 10, 10, 14))  # a thicker plate arrives
    R2 = extract_relations(prod, cache=cache)
    assert R2.stats["pairs_computed"] == 2 and R2.stats["parts_rasterised"] == 1
    assert np.array_equal(R2.stacked(), extract_relations(prod).stacked())


def test_ring_is_stretched_until_a_direction_frees():
    # a band around a grooved pulley: rigidly it cannot come off in any direction
    pulley = _cyl(10, 0, 2) + _cyl(8, 2, 6) + _cyl(10, 6, 8)
    band = _cyl(9, 2.5, 5.5) - _cyl(8.05, 2, 6)
    R = extract_relations(Product("band", [_part("pulley", pulley), _part("band", band, "ring")]))
    assert R.ring_scale["band"] > 1.0
    assert R.free("-z", "band", "pulley") or R.free("+z", "band", "pulley")
    assert not R.I.any()  # ring: insertion row and column zero


@pytest.mark.parametrize("problem, match", [
    ("zero", "zero parts"),
    ("duplicate", "duplicate part id 'a'"),
    ("nan", "'b'.*NaN"),
    ("open", "'b'.*not watertight"),
    ("kind", "'b'.*unknown deformable"),
    ("inside", "'a' and 'b' interpenetrate"),
])
def test_bad_input_names_part_and_problem(problem, match):
    a = _part("a", _box(0, 10, 0, 10, 0, 10))
    b = _part("b", _box(10, 20, 0, 10, 0, 10))
    parts = [a, b]
    if problem == "zero":
        parts = []
    elif problem == "duplicate":
        b.id = "a"
    elif problem == "nan":
        b.mesh.vertices[0, 0] = np.nan
    elif problem == "open":
        b.mesh = trimesh.Trimesh(b.mesh.vertices, b.mesh.faces[:-1], process=False)
    elif problem == "kind":
        b.deformable = "jelly"
    elif problem == "inside":
        b.mesh = _mesh(_box(2, 8, 2, 8, 2, 8))  # fully inside a: BVH collision would not see it
    with pytest.raises(ProductError, match=match):
        extract_relations(Product("bad", parts))


def test_a_units_mistake_is_refused_before_rays_are_cast():
    """Meshes in mm read as metres (x 1000): the 10 mm blocks become 10 m ones. The ray layers at the 0.25 mm
    grid would take (10 m / 0.25 mm)^2 cells per axis and part (about 1.5 TB): refused with the hint first."""
    a = _part("a", _box(0, 10, 0, 10, 0, 10))
    b = _part("b", _box(10, 20, 0, 10, 0, 10))
    for p in (a, b):
        p.mesh.apply_scale(1000.0)
    product = Product("units", [a, b])
    assert ray_bytes(_part_boxes(product), Tolerances().grid, Tolerances()) > 1e12
    with pytest.raises(ProductError, match=r"parts are 10 m across \(part 'a'.*is `units` right\?"):
        extract_relations(product)


def test_the_ray_grid_is_coarsened_to_fit_the_memory_cap():
    """Two blocks side by side: at a coarser grid (the cap is small) the relations are the same (box faces
    lie on the grid lines or between them: exact at either spacing); a cap no grid up to max_grid fits is
    refused, naming the sizes."""
    product = Product("pair", [_part("a", _box(0, 10, 0, 10, 0, 10)), _part("b", _box(10, 20, 0, 10, 0, 10))])
    fine = extract_relations(product)
    need = ray_bytes(_part_boxes(product), Tolerances().grid, Tolerances())
    tol = Tolerances(max_ray_mb=need / 3 / 1e6)
    coarse = extract_relations(product, tol=tol)
    h = coarse.stats["grid_m"]
    assert h > Tolerances().grid and fine.stats["grid_m"] == Tolerances().grid
    assert ray_bytes(_part_boxes(product), h, tol) <= tol.max_ray_mb * 1e6
    for d in DIRECTIONS:
        assert (coarse.M[d] == fine.M[d]).all(), d
    assert (coarse.C == fine.C).all()
    with pytest.raises(ProductError, match=r"a .* grid to fit its .* MB cap \(coarsest 2 mm\).*is `units` right"):
        extract_relations(product, tol=Tolerances(max_ray_mb=need / 1000 / 1e6))
