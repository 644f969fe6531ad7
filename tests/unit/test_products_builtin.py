"""Built-in products: every one loads clean, contacts follow the convention, truths are present."""

from __future__ import annotations

import itertools

import fcl
import manifold3d as mf
import numpy as np
import pytest
import trimesh

from arcell.products import list_products, load_product
from arcell.products.geometry import CONTACT_TOL_M, MIN_GAP_M

SMALL = ["motor_plate_bolts", "case_study_1", "case_study_1_long_pin"]
COUNTS = {"motor_plate_bolts": 3, "case_study_1": 5, "case_study_1_long_pin": 5, "belt_drive": 33, "belt_drive_wires": 36,
          "belt_drive_ratio": 33, "flat_belt_drive": 27, "chain_drive": 27, "belt_drive_big_pulley": 33,
          "belt_drive_long_shaft": 33}
SWAPS = {"belt_drive_big_pulley": "output_pulley", "belt_drive_long_shaft": "output_shaft"}


def _fcl(mesh: trimesh.Trimesh) -> fcl.CollisionObject:
    bvh = fcl.BVHModel()
    bvh.beginModel(len(mesh.vertices), len(mesh.faces))
    bvh.addSubModel(mesh.vertices, mesh.faces)
    bvh.endModel()
    return fcl.CollisionObject(bvh, fcl.Transform())


def _manifold(mesh: trimesh.Trimesh) -> mf.Manifold:
    return mf.Manifold(mf.Mesh(vert_properties=np.asarray(mesh.vertices, np.float32),
                               tri_verts=np.asarray(mesh.faces, np.uint32)))


def contacts_and_overlaps(product) -> tuple[set[frozenset], float, float]:
    """(pairs within CONTACT_TOL, largest pairwise overlap m^3, smallest non-contact gap m)."""
    meshes = {p.id: p.mesh_in_product() for p in product.parts}
    objs = {k: _fcl(m) for k, m in meshes.items()}
    solids = {k: _manifold(m) for k, m in meshes.items()}
    contacts, worst, least_gap = set(), 0.0, np.inf
    for a, b in itertools.combinations(meshes, 2):
        if not meshes[a].bounds[0].__le__(meshes[b].bounds[1] + MIN_GAP_M).all() or \
                not meshes[b].bounds[0].__le__(meshes[a].bounds[1] + MIN_GAP_M).all():
            continue
        d = fcl.distance(objs[a], objs[b], fcl.DistanceRequest(), fcl.DistanceResult())
        if d <= CONTACT_TOL_M:
            contacts.add(frozenset((a, b)))
            worst = max(worst, (solids[a] ^ solids[b]).volume())
        else:
            least_gap = min(least_gap, d)
    return contacts, worst, least_gap


def test_registry_lists_required_products():
    assert list_products() == list(COUNTS)


@pytest.mark.parametrize("name", list(COUNTS))
def test_every_builtin_is_clean(name):
    """Watertight, finite, part count, truths name real parts, truth pairs touch, nothing overlaps."""
    p = load_product(name)
    assert len(p.parts) == COUNTS[name]
    ids = set(p.ids)
    assert len(ids) == len(p.parts)
    for part in p.parts:
        assert part.mesh.is_watertight and np.isfinite(part.mesh.vertices).all(), part.id
        assert part.mesh.volume > 0 and part.resolved_mass > 0, part.id
        R = part.pose[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    ins = p.truth["insertions"]
    assert ins and len(set(ins)) == len(ins)
    assert all(m in ids and f in ids and m != f for m, f in ins)
    contacts, worst, gap = contacts_and_overlaps(p)
    assert worst < 1e-12, "parts overlap in the assembled pose"
    assert gap >= MIN_GAP_M, "a non-contact gap is inside the ambiguous band"
    assert {frozenset(x) for x in ins} <= contacts  # a male touches its female (fit clearance)
    for part in p.parts:  # every part touches something: nothing floats
        assert any(part.id in c for c in contacts), part.id
    # deformable parts: one ring in every drive; strings only with pins into the terminal block
    kinds = {q.id: q.deformable for q in p.parts}
    if name not in SMALL:
        assert sum(k == "ring" for k in kinds.values()) == 1
        assert all(kinds[m] != "ring" and kinds[f] != "ring" for m, f in ins)
    for pid, k in kinds.items():
        if k == "string":  # male through its pin; the pin is a body of its own beside the cable
            assert (pid, "terminal_block") in ins
            assert len(p.part(pid).mesh.split(only_watertight=True)) == 2


@pytest.mark.parametrize("name, swapped", list(SWAPS.items()))
def test_surprise_swaps_change_one_mesh(name, swapped):
    base, swap = load_product("belt_drive"), load_product(name)
    assert base.ids == swap.ids
    changed = [a.id for a, b in zip(base.parts, swap.parts)
               if a.mesh.identifier_hash != b.mesh.identifier_hash or not np.array_equal(a.pose, b.pose)]
    assert changed == [swapped]
    assert base.truth["insertions"] == swap.truth["insertions"]
    assert swap.part(swapped).mesh.volume > base.part(swapped).mesh.volume


@pytest.mark.parametrize("name", SMALL)
def test_small_builtins_contacts_exact(name):
    p = load_product(name)
    ids = set(p.ids)
    for part in p.parts:
        assert part.mesh.is_watertight and np.isfinite(part.mesh.vertices).all()
        assert part.mesh.volume > 0 and part.resolved_mass > 0
    assert p.truth["insertions"] and all(m in ids and f in ids for m, f in p.truth["insertions"])
    contacts, worst, gap = contacts_and_overlaps(p)
    assert contacts == {frozenset(c) for c in p.truth["contacts"]}
    assert worst < 1e-12  # 1 mm^3 = 1e-9 m^3
    assert gap >= MIN_GAP_M


def test_case_study_1_matches_fig_3_13():
    p = load_product("case_study_1")
    assert p.ids == ["p1", "p2", "p3", "p4", "p5"]
    M = np.zeros((5, 5), int)
    for m, f in p.truth["insertions"]:
        M[int(m[1]) - 1, int(f[1]) - 1] = 1
    np.testing.assert_array_equal(M, [[0, 1, 1, 0, 1], [0] * 5, [0] * 5, [1, 0, 0, 0, 1], [0] * 5])


def test_motor_plate_bolts_fig_4_3():
    p = load_product("motor_plate_bolts")
    assert p.ids == ["motor", "plate", "bolts"]
    motor, plate, bolts = (p.part(i).mesh_in_product() for i in p.ids)
    assert motor.bounds[1][2] > plate.bounds[1][2]  # shaft sticks up through the plate
    assert motor.bounds[0][2] < bolts.bounds[0][2] < plate.bounds[0][2] < plate.bounds[1][2] < bolts.bounds[1][2]


def test_builtin_copies_are_independent():
    a = load_product("case_study_1")
    a.parts[0].mesh.apply_translation([1, 0, 0])
    a.parts[0].pose[0, 3] = 5.0
    b = load_product("case_study_1")
    assert b.parts[0].pose[0, 3] == 0.0 and b.parts[0].mesh.bounds[1][0] < 0.1


def test_replicate_and_subset_for_scaling_studies():
    from arcell.products.builtin import replicate, subset

    bd = load_product("belt_drive")
    two = replicate(bd, 2)
    assert len(two.parts) == 66 and len(set(two.ids)) == 66
    assert len(two.truth["insertions"]) == 2 * len(bd.truth["insertions"])
    a, b = two.part("motor").mesh_in_product(), two.part("motor@2").mesh_in_product()
    assert b.bounds[0][1] - a.bounds[0][1] == pytest.approx(0.25)
    assert b.bounds[0][1] > two.part("base_plate").mesh_in_product().bounds[1][1]  # copies apart
    few = subset(bd, bd.ids[:10])
    assert len(few.parts) == 10 and all(m in few.ids and f in few.ids for m, f in few.truth["insertions"])


def test_regenerate_from_recorded_parameters():
    from arcell.products.belt import DriveConfig, drive

    p = load_product("belt_drive_ratio")
    gen = p.truth["generator"]
    q = drive(DriveConfig(**gen["params"]))
    assert q.ids == p.ids
    assert all(a.mesh.identifier_hash == b.mesh.identifier_hash for a, b in zip(p.parts, q.parts))
