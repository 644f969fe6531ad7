"""cell_sim as a spare: render workers started ahead from its command line, taken only for the same params."""

from __future__ import annotations

import dataclasses

import pytest
import yaml

from arcell.params import PARAMS_DIR, read_params_file
from arcell_nodes import cell_sim
from sim.cell import Cell
from sim.params import CellParams

pytestmark = pytest.mark.timeout(180)


def test_a_spare_starts_warm_render_workers_that_the_node_takes_for_the_same_params_only(tmp_path):
    params = read_params_file(PARAMS_DIR / "cell_sim.yaml", "cell_sim")
    params.update(renderer="tiny")  # quicker than EGL here; the same path
    pf = tmp_path / "cell_sim.yaml"
    pf.write_text(yaml.safe_dump({"cell_sim": {"ros__parameters": params}}))
    argv = ["arcell_nodes.cell_sim", "--ros-args", "--params-file", str(pf), "-r", "__node:=cell_sim"]
    P = CellParams(**params)
    got: dict = {}
    try:
        cell_sim.prepare(argv)
        workers = dict(cell_sim._prepared)
        assert sorted(workers) == sorted(cell_sim.names.CAMERAS) and all(w.alive() for w in workers.values())
        assert cell_sim.take_prepared(dataclasses.replace(P, camera_rate_hz=5.0)) == {}  # other params
        assert cell_sim._prepared == {}
        for w in workers.values():
            w._proc.join(5.0)
            assert not w.alive()  # closed, not leaked

        cell_sim.prepare(argv)
        workers = dict(cell_sim._prepared)
        got = cell_sim.take_prepared(P)
        assert got == workers and cell_sim._prepared == {}
        w = got["overhead"]  # it renders
        physics = Cell(dataclasses.replace(P, renderer="tiny"))
        w.submit(0.0, physics.kinematic_state(), physics.part_specs(), 1)
        physics.close()
        frames = None
        while frames is None:
            frames = w.poll(30.0)
        assert frames[0].rgb.shape == (P.overhead_height, P.overhead_width, 3)
    finally:
        cell_sim.close_all([*cell_sim._prepared.values(), *got.values()])
        cell_sim._prepared.clear()
