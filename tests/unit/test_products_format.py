"""Product format: save/load round trips, pose forms, scene import, and bad-input errors."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import yaml

from arcell.products import ProductError, load_product, load_scene, save_product, save_scene
from arcell.products.format import matrix_to_rpy, parse_pose, rpy_to_matrix
from arcell.products.model import Part, Product


def _same(a: Product, b: Product, atol: float = 1e-7) -> None:
    assert [p.id for p in a.parts] == [p.id for p in b.parts]
    for p, q in zip(a.parts, b.parts):
        assert p.deformable == q.deformable and p.name == q.name
        np.testing.assert_allclose(q.pose, p.pose, atol=atol)
        np.testing.assert_allclose(q.mesh.volume, p.mesh.volume, rtol=1e-4)
        np.testing.assert_allclose(q.mesh.bounds, p.mesh.bounds, atol=atol)
        assert q.resolved_mass == pytest.approx(p.resolved_mass, rel=1e-4)


@pytest.mark.parametrize("units", ["mm", "m"])
@pytest.mark.parametrize("pose_format", ["matrix", "xyz_rpy"])
def test_round_trip(tmp_path, units, pose_format):
    p = load_product("case_study_1")
    save_product(p, tmp_path / "cs1", units=units, pose_format=pose_format)
    doc = yaml.safe_load((tmp_path / "cs1" / "product.yaml").read_text())
    assert doc["units"] == units
    q = load_product(tmp_path / "cs1")
    _same(p, q)
    assert q.truth["insertions"] == p.truth["insertions"]
    assert q.source == tmp_path / "cs1"


def test_round_trip_via_yaml_path_and_mm_values(tmp_path):
    p = load_product("motor_plate_bolts")
    yml = save_product(p, tmp_path / "mpb", units="mm")
    doc = yaml.safe_load(yml.read_text())
    motor = next(d for d in doc["parts"] if d["id"] == "motor")
    assert motor["pose"][2][3] == pytest.approx(-25.0)  # translations written in mm
    assert motor["mass"] == pytest.approx(0.25)  # kg whatever the units
    mesh = trimesh.load(str(tmp_path / "mpb" / motor["mesh"]))
    assert mesh.extents.max() > 10  # mesh numbers in mm too
    _same(p, load_product(str(yml)))


def test_rotated_pose_round_trip(tmp_path):
    R = rpy_to_matrix([0.3, -0.7, 2.1])
    np.testing.assert_allclose(rpy_to_matrix(matrix_to_rpy(R)), R, atol=1e-12)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [0.01, -0.02, 0.03]
    part = Part("a", "box", trimesh.creation.box([0.01, 0.02, 0.03]), T, density=1000.0)
    p = Product("one", [part])
    for fmt in ("matrix", "xyz_rpy"):
        save_product(p, tmp_path / fmt, units="mm", pose_format=fmt)
        np.testing.assert_allclose(load_product(tmp_path / fmt).parts[0].pose, T, atol=1e-9)


def test_pose_forms():
    T = parse_pose({"xyz": [1, 2, 3], "rpy": [0, 0, np.pi / 2]}, 1e-3, "x")
    np.testing.assert_allclose(T[:3, 3], [1e-3, 2e-3, 3e-3])
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(parse_pose(None, 1.0, "x"), np.eye(4))
    with pytest.raises(ProductError, match="part 'q'.*4x4"):
        parse_pose([[1, 0], [0, 1]], 1.0, "part 'q'")
    with pytest.raises(ProductError, match="rigid transform"):
        parse_pose((2 * np.eye(4)).tolist(), 1.0, "part 'q'")


def _folder(tmp_path, parts, units="mm", **extra):
    d = tmp_path / "prod"
    (d / "meshes").mkdir(parents=True, exist_ok=True)
    trimesh.creation.box([10, 10, 10]).export(str(d / "meshes" / "cube.stl"))
    doc = {"name": "t", "units": units, "parts": parts, **extra}
    (d / "product.yaml").write_text(yaml.safe_dump(doc))
    return d


GOOD = {"id": "a", "mesh": "meshes/cube.stl"}


def test_minimal_folder_defaults(tmp_path):
    p = load_product(_folder(tmp_path, [GOOD]))
    part = p.parts[0]
    assert part.deformable == "rigid" and part.density == 2700.0
    assert part.mesh.extents == pytest.approx([0.01] * 3)
    np.testing.assert_allclose(part.pose, np.eye(4))


@pytest.mark.parametrize("parts, units, match", [
    ([], "mm", "zero parts"),
    ([GOOD, GOOD], "mm", "part 'a': duplicate part id"),
    ([GOOD], "inch", "unknown units 'inch'"),
    ([{**GOOD, "deformable": "jelly"}], "mm", "part 'a': unknown deformable kind 'jelly'"),
    ([{"id": "b", "mesh": "meshes/nope.stl"}], "mm", "part 'b': mesh file .* not found"),
    ([{"id": "c"}], "mm", "part 'c': no mesh"),
    ([{**GOOD, "mass": -1}], "mm", "part 'a': mass"),
    ([{**GOOD, "pose": [[1, 2], [3, 4]]}], "mm", "part 'a': pose"),
    ([{**GOOD, "id": 7}], "mm", r"parts\[0\] id 7 is an integer: a part id must be a non-empty string; quote it"),
    ([{**GOOD, "id": True}], "mm", r"parts\[0\] id True is a boolean"),
    ([{**GOOD, "id": ""}], "mm", r"parts\[0\] id '' is empty"),
])
def test_bad_folders(tmp_path, parts, units, match):
    with pytest.raises(ProductError, match=match):
        load_product(_folder(tmp_path, parts, units=units))


def test_bad_meshes(tmp_path):
    d = _folder(tmp_path, [{"id": "open", "mesh": "meshes/open.stl"}])
    box = trimesh.creation.box([1, 1, 1])
    trimesh.Trimesh(box.vertices, box.faces[:-2]).export(str(d / "meshes" / "open.stl"))
    with pytest.raises(ProductError, match="part 'open': mesh is not watertight"):
        load_product(d)
    (d / "meshes" / "open.stl").write_bytes(b"solid garbage\n this is not a mesh \x00\x01")
    with pytest.raises(ProductError, match="part 'open': mesh file .* (corrupt|empty)"):
        load_product(d)
    v = box.vertices.copy()
    v[0, 0] = np.nan
    (d / "meshes" / "open.obj").write_text(
        "".join(f"v {a} {b} {c}\n" for a, b, c in v) + "".join(f"f {i + 1} {j + 1} {k + 1}\n" for i, j, k in box.faces))
    (d / "product.yaml").write_text(yaml.safe_dump({"units": "mm", "parts": [{"id": "nan", "mesh": "meshes/open.obj"}]}))
    with pytest.raises(ProductError, match="part 'nan'"):
        load_product(d)


def test_not_a_product(tmp_path):
    with pytest.raises(ProductError, match="neither a built-in"):
        load_product("no_such_product")
    with pytest.raises(ProductError, match="no product.yaml"):
        load_product(tmp_path)
    assert issubclass(ProductError, ValueError)


def test_scene_glb_round_trip(tmp_path):
    p = load_product("motor_plate_bolts")
    glb = save_scene(p, tmp_path / "assembly.glb")
    q = load_scene(glb, units="m")
    assert q.ids == p.ids
    for part in p.parts:
        other = q.part(part.id)
        np.testing.assert_allclose(other.pose, part.pose, atol=1e-7)
        np.testing.assert_allclose(other.mesh_in_product().bounds, part.mesh_in_product().bounds, atol=1e-6)
        assert other.mesh.is_watertight
    # and written out as a product folder
    save_product(q, tmp_path / "imported")
    assert sorted(load_product(tmp_path / "imported").ids) == sorted(p.ids)


def test_scene_obj_mm(tmp_path):
    scene = trimesh.Scene()
    a = trimesh.creation.box([10, 10, 10])
    b = trimesh.creation.cylinder(radius=2, height=30)
    b.apply_translation([0, 0, 20])
    scene.add_geometry(a, node_name="block", geom_name="block")
    scene.add_geometry(b, node_name="rubber_band", geom_name="rubber_band")
    path = tmp_path / "asm.obj"
    scene.export(str(path))
    q = load_product(path, units="mm")
    assert sorted(q.ids) == ["block", "rubber_band"]
    assert q.part("rubber_band").deformable == "ring"
    np.testing.assert_allclose(q.part("rubber_band").pose[:3, 3], [0, 0, 0.02], atol=1e-9)
    np.testing.assert_allclose(q.part("block").mesh.extents, [0.01] * 3, atol=1e-9)


def test_belt_drive_scene_and_folder_round_trip(tmp_path):
    p = load_product("belt_drive")
    q = load_scene(save_scene(p, tmp_path / "bd.glb"))
    assert q.ids == p.ids and len(q.parts) == 33
    assert q.part("rubber_band").deformable == "ring"
    save_product(p, tmp_path / "bd", units="m", pose_format="xyz_rpy")
    r = load_product(tmp_path / "bd")
    _same(p, r, atol=1e-6)
    assert r.truth["insertions"] == p.truth["insertions"]


def test_cli_list_export_show(tmp_path, capsys):
    from arcell.cli.main import main

    assert main(["products"]) == 0
    out = capsys.readouterr().out
    assert "belt_drive " in out and " 33 " in out and "case_study_1" in out
    assert main(["products", "export", "case_study_1", str(tmp_path / "cs1"), "--glb"]) == 0
    assert (tmp_path / "cs1" / "product.yaml").is_file() and (tmp_path / "cs1" / "assembly.glb").is_file()
    assert main(["products", "show", str(tmp_path / "cs1")]) == 0
    assert "p1->p2" in capsys.readouterr().out
    assert main(["products", "show", "nope"]) == 1
    assert "neither a built-in" in capsys.readouterr().err
