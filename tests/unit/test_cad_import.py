"""Real CAD in: STEP assemblies made in code (build123d) and vendor-like STLs import and plan as they are.

Every sample is modelled at nominal size, so its assembled pose has an interference fit; each
imports with no manual edit and plans to a feasible sequence that keeps the precedences derived
by hand (arcell.products.samples.HAND_ORDERS). The generated files live in tmp_path.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import yaml

from arcell.cli.main import main as cli
from arcell.planning.explain import explain_infeasible
from arcell.planning.ga import SequenceProblem, feasible_directions
from arcell.planning.nsga import GAParams
from arcell.planning.planner import SequencePlanner, SequencePlannerParams, plan_product
from arcell.planning.relations import Tolerances, extract_relations
from arcell.products import ProductError, load_product, save_product
from arcell.products.cad import import_cad, import_step

samples = pytest.importorskip("arcell.products.samples")
pytest.importorskip("build123d")

GA = GAParams(generations=30, iterations=2, seed=0)


@pytest.fixture(scope="module")
def steps(tmp_path_factory):
    d = tmp_path_factory.mktemp("cad")
    return {name: samples.write_step(make(), d / f"{name}.step") for name, make in samples.SAMPLES.items()}


def _hand_order_feasible(R, order):
    sp = SequenceProblem.from_relations(R)
    idx = [R.index(p) for p in order]
    return all(feasible_directions(sp, i, idx[:k]) for k, i in enumerate(idx))


@pytest.mark.parametrize("name", list(samples.SAMPLES))
def test_sample_imports_and_plans_in_the_hand_derived_order(steps, name):
    hand = samples.HAND_ORDERS[name]
    product = import_step(steps[name])
    assert sorted(product.ids) == sorted(hand["order"])  # one part per solid, named from the tree
    plan = plan_product(product, GA)
    assert plan.best.feasible, plan.infeasibility
    order = plan.best.order
    for a, b in hand["before"]:
        assert order.index(a) < order.index(b), (a, b, order)
    assert _hand_order_feasible(plan.relations, hand["order"])
    kinds = {tuple(sorted(o["parts"])): (o["kind"], o["treatment"], o["axis"]) for o in plan.relations.overlaps}
    for pair, kind in hand["fits"].items():
        assert kinds[tuple(sorted(pair))] == (kind, "fit", "z"), kinds
    for (a, b), _ in hand["fits"].items():  # a fit pair is in contact
        assert plan.relations.contact[plan.relations.index(a), plan.relations.index(b)]


def test_thread_fit_is_constrained_along_its_axis_and_the_bolt_comes_down(steps):
    product = import_step(steps["bolt_tapped"])
    R = extract_relations(product)
    i, j = R.index("bolt"), R.index("block")
    assert R.C[i, j] >= 10  # radially, tilting and along z; only turning about z stays free
    assert R.M["-z"][i, j]  # bolt down into the tapped hole: the thread's overlap does not block it
    assert not R.M["+z"][i, j]  # from below its head would pass through the block


def test_step_units_names_and_placements(steps, tmp_path):
    p = import_step(steps["bolt_tapped"])
    bolt = p.part("bolt")
    assert bolt.pose[:3, 3] == pytest.approx([0, 0, 6e-3], abs=1e-9)  # the STEP placement, in metres
    assert bolt.mesh.extents == pytest.approx([8e-3, 8e-3, 14e-3], abs=0.1e-3)
    text = steps["bolt_tapped"].read_text().replace("SI_UNIT(.MILLI.,.METRE.)", "SI_UNIT($,.METRE.)")
    metres = tmp_path / "metres.step"
    metres.write_text(text)
    q = import_step(metres)
    assert q.part("bolt").pose[:3, 3] == pytest.approx([0, 0, 6.0], abs=1e-6)  # the file said metres
    assert q.part("bolt").mesh.extents[2] == pytest.approx(14.0, abs=0.1)


def test_modelling_error_is_refused_naming_both_parts_and_the_fix(tmp_path):
    import build123d as b

    block = samples._box(30, 30, 15)
    cube = samples._box(10, 10, 10)
    asm = b.Compound(label="bad", children=[samples._place(block, (0, 0, 0), "block"),
                                            samples._place(cube, (0, 0, 10), "cube")])  # sunk 5 mm into the block
    product = import_step(samples.write_step(asm, tmp_path / "bad.step"))
    with pytest.raises(ProductError) as e:
        extract_relations(product)
    msg = str(e.value)
    assert "'block' and 'cube' interpenetrate" in msg and "not a fit" in msg and "fix:" in msg, msg
    assert "fits: [{parts: [block, cube]" in msg


def test_fit_limit_from_params_and_declared_fits(steps, tmp_path):
    product = import_step(steps["bolt_tapped"])  # the thread overlaps 13 % of the bolt
    with pytest.raises(ProductError, match="beyond the fit limit 5 %"):
        extract_relations(product, tol=Tolerances(max_fit_overlap_frac=0.05))
    folder = tmp_path / "declared"
    save_product(product, folder)
    doc = yaml.safe_load((folder / "product.yaml").read_text())
    doc["fits"] = [{"parts": ["bolt", "block"], "kind": "thread"}]
    (folder / "product.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    declared = load_product(folder)
    R = extract_relations(declared, tol=Tolerances(max_fit_overlap_frac=0.05))  # declared: accepted
    (ov,) = R.overlaps
    assert ov["declared"] and ov["kind"] == "thread" and ov["treatment"] == "fit"


def test_infeasible_product_names_the_stuck_part_and_its_blockers(tmp_path):
    import build123d as b

    shell = samples._box(30, 30, 30) - b.Pos(0, 0, 5) * samples._box(20, 20, 20)  # a closed box
    inner = samples._box(10, 10, 10)
    asm = b.Compound(label="boxed", children=[samples._place(shell, (0, 0, 0), "case"),
                                              samples._place(inner, (0, 0, 10), "die")])
    path = samples.write_step(asm, tmp_path / "boxed.step")
    R = extract_relations(import_step(path))
    why = explain_infeasible(R)
    assert why is not None
    stuck = {r["part"]: r["blockers"] for r in why["stuck"]}
    assert stuck == {"case": ["die"], "die": ["case"]}
    assert "enclosed" in why["stuck"][0]["causes"][why["stuck"][0]["blockers"][0]]
    core = SequencePlanner(SequencePlannerParams(product=str(path), generations=5, iterations=1))
    ok, msg = core.plan()
    assert not ok and "INFEASIBLE" in msg and "'die' is held by 'case'" in msg, msg


def _with_tjunction(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Split one edge on one side only: a vertex on another triangle's edge (a zero-area hole)."""
    V, F = mesh.vertices.copy(), mesh.faces.copy()
    e = mesh.face_adjacency_edges[0]
    f0 = mesh.face_adjacency[0][0]
    V = np.vstack([V, V[e].mean(axis=0)])
    k = len(V) - 1
    tri = F[f0].tolist()
    w = next(x for x in tri if x not in e)
    i = tri.index(w)
    a, b = tri[(i + 1) % 3], tri[(i + 2) % 3]
    F = np.vstack([np.delete(F, f0, axis=0), [[w, a, k], [w, k, b]]])
    return trimesh.Trimesh(V, F, process=False)


def test_vendor_stls_with_tjunctions_and_small_holes_import_and_plan(tmp_path):
    folder = tmp_path / "vendor"
    folder.mkdir()
    shaft = trimesh.creation.cylinder(radius=4.0, height=40.0, sections=48)
    pulley = trimesh.creation.annulus(r_min=4.0, r_max=15.0, height=12.0, sections=48)
    base = trimesh.creation.box([40.0, 40.0, 10.0])
    holed = trimesh.Trimesh(pulley.vertices, np.delete(pulley.faces, [0], axis=0), process=False)
    _with_tjunction(holed).export(str(folder / "pulley.stl"))
    _with_tjunction(base).export(str(folder / "base.stl"))
    shaft.export(str(folder / "shaft.stl"))
    poses = {"units": "mm", "poses": {"base": {"xyz": [0, 0, -5]}, "shaft": {"xyz": [0, 0, 20]},
                                      "pulley": {"xyz": [0, 0, 30]}}}
    (folder / "poses.yaml").write_text(yaml.safe_dump(poses))
    product = import_cad(folder)
    rp, rb = product.repairs["pulley"], product.repairs["base"]
    assert rp.tjunctions_closed == 1 and rp.holes_closed == 1 and rb.tjunctions_closed == 1
    assert rp.volume_change_pct < 1.0 and rb.volume_change_pct == 0.0
    assert product.part("pulley").mesh.is_watertight
    plan = plan_product(product, GA)
    assert plan.best.feasible
    assert _hand_order_feasible(plan.relations, ["base", "shaft", "pulley"])


def test_cli_import_then_plan_lists_the_overlaps(steps, tmp_path, capsys):
    out = tmp_path / "imported"
    assert cli(["products", "import", str(steps["snap_ring"]), "-o", str(out), "--tolerance", "0.02"]) == 0
    text = capsys.readouterr().out
    assert "3 parts" in text and "snap_ring" in text
    assert cli(["plan", str(out), "--generations", "20", "--iterations", "1", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "overlaps in the assembled pose: 1" in text
    assert "snap fit along z" in text and "'snap_ring' deforms over 'shaft'" in text


def test_cli_refusal_names_part_defect_and_fix(tmp_path, capsys):
    folder = tmp_path / "open"
    folder.mkdir()
    box = trimesh.creation.box([10, 10, 10])
    trimesh.Trimesh(box.vertices, box.faces[:-2], process=False).export(str(folder / "lid.stl"))
    assert cli(["products", "import", str(folder), "-o", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert "part 'lid'" in err and "not watertight" in err and "fix:" in err and "16.7 %" in err, err
