"""The scenario's choice of execution path (ScenarioParams.insertion, `arcell up --physics`): what cell_sim is
started with, and the collision pieces cut before execute into the cache cell_sim reads."""

from __future__ import annotations

import types

import pytest
import yaml

from arcell.cell import scenario
from arcell.params import PARAMS_DIR


def _args(tmp_path, **kw):
    return types.SimpleNamespace(run_dir=tmp_path / "run", params_dir=None, **kw)


def test_the_default_stays_the_join_path_and_physics_asks_cell_sim_for_friction_and_pieces(tmp_path, monkeypatch):
    from arcell.supervision.spec import load_config, specs_from_config

    assert scenario.load_params(_args(tmp_path)).insertion == "join"
    assert scenario.cell_physics_args(scenario.load_params(_args(tmp_path))) == []
    P = scenario.load_params(_args(tmp_path, physics=True))
    assert P.insertion == "skill"
    assert scenario.cell_physics_args(P) == ["-p", "grasp_model:=friction", "-p", "part_collision:=pieces"]
    monkeypatch.setattr(scenario, "_start_detector", lambda *a, **k: (None, "not started in this test"))
    for physics, want in ((False, False), (True, True)):
        specs = scenario.prepare("case_study_1", specs_from_config(load_config()), _args(tmp_path, physics=physics))
        cell = next(s for s in specs if s.name == "cell_sim").ros_args
        assert ("grasp_model:=friction" in cell and "part_collision:=pieces" in cell) == want, cell
    with pytest.raises(ValueError, match="insertion"):
        scenario.ScenarioParams(insertion="teleport")


def _params_dir(tmp_path):
    """A params folder whose cell_sim.yaml points the collision cache at the test's own folder."""
    d = tmp_path / "params"
    d.mkdir()
    cs = yaml.safe_load((PARAMS_DIR / "cell_sim.yaml").read_text())
    cs["cell_sim"]["ros__parameters"]["collision_cache"] = str(tmp_path / "collision")
    (d / "cell_sim.yaml").write_text(yaml.safe_dump(cs))
    return d


def test_collision_pieces_are_cut_into_the_cache_cell_sim_reads(tmp_path):
    import trimesh

    from sim.cell import Cell
    from sim.params import CellParams

    ring = trimesh.creation.annulus(r_min=0.004, r_max=0.008, height=0.003)  # a washer: its hole must stay open
    mesh = tmp_path / "washer.stl"
    ring.export(mesh)
    args = types.SimpleNamespace(params_dir=_params_dir(tmp_path))
    with pytest.raises(scenario._Interrupted):
        scenario.warm_collision_pieces({"washer": str(mesh)}, args, stop=lambda: True)
    assert not (tmp_path / "collision").exists() or not any((tmp_path / "collision").iterdir())
    cut = scenario.warm_collision_pieces({"washer": str(mesh)}, args)
    assert set(cut) == {"washer"}
    cached = sorted(p.suffix for p in (tmp_path / "collision").iterdir())
    assert cached == [".npz", ".obj"], cached
    # the cell, with the same params, loads them instead of cutting: its spawn reports a cached decomposition
    cell = Cell(CellParams(renderer="tiny", part_collision="pieces", collision_cache=str(tmp_path / "collision")))
    try:
        cell.spawn_part("washer", str(mesh), [[1, 0, 0, 0.4], [0, 1, 0, 0.1], [0, 0, 1, 0.01], [0, 0, 0, 1]])
        assert cell.part_collision("washer")["cached"] is True
    finally:
        cell.close()
