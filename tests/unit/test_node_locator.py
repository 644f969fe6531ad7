"""The scenario's locator over the detector node (arcell.cell.scenario._NodeLocator), on a stand-in link."""

from __future__ import annotations

import types

import numpy as np


class _Link:
    """What _NodeLocator asks of the graph link: the overhead camera, the sim clock and one frame's detections."""

    def __init__(self, T_cam, K):
        self.T_cam, self.K, self.payload = T_cam, K, None

    def watch_detections(self):
        pass

    def watch_image(self, camera):
        pass

    def cmd(self, op, **kw):
        assert op == "camera" and kw["camera"] == "overhead"
        return {"K": [self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]], "pose": self.T_cam.tolist()}

    def sim_time(self, timeout=30.0):
        return 0.0

    def wait_sim(self, dt):
        pass

    def detections_after(self, t, timeout=5.0):
        return self.payload


def _detection(uv, score=0.9):
    return {"bbox": {"center": {"position": {"x": float(uv[0]), "y": float(uv[1])}}},
            "results": [{"hypothesis": {"class_id": "part", "score": score}}]}


def test_a_part_waiting_in_the_tray_keeps_its_detection_to_itself():
    """Random layout, two parts on the tray at once (the second looked at ahead of a hold, the first still waiting
    for its pick): the second part's look, searching the whole tray, does not take the first part's detection
    though that one lies nearer the search centre; once the first is picked its place is free again."""
    from arcell.cell import assembly as asm
    from arcell.cell.scenario import ScenarioParams, _NodeLocator
    from arcell.learning import tray
    from arcell.products.registry import builtin_product
    from sim.cameras import look_at

    product = builtin_product("belt_drive")
    K = np.array([[554.0, 0, 320], [0, 554.0, 240], [0, 0, 1]])
    T_cam = look_at([0.5, 0.0, 1.3], [0.5, 0.0, 0.0], (1.0, 0, 0))
    link = _Link(T_cam, K)
    ex = types.SimpleNamespace(product=product)
    loc = _NodeLocator(link, lambda: "ckpt", [ex], ScenarioParams(), types.SimpleNamespace(status=lambda *a: None))
    lo, hi = np.array([0.30, 0.30]), np.array([0.50, 0.50])
    slot = asm.translation([0.4, 0.4, 0.02])

    def present(pid, xy):
        S = slot.copy()
        S[:2, 3] = xy
        loc.presented_in_area(pid, np.eye(3), lo, hi)
        return asm.tray_presentation(product, pid, np.eye(3), S)

    def uv_of(pid, T):
        return tray.project(K, T_cam, tray.centre_of(product.part(pid).mesh.vertices, T)[None])[0]

    T_a, T_b = present("motor_plate", [0.41, 0.39]), None
    link.payload = {"detections": [_detection(uv_of("motor_plate", T_a))]}
    xy_a, _ = loc("motor_plate", 0, T_a)
    assert xy_a is not None and "motor_plate" in loc.waiting
    T_b = present("idler_pulley", [0.33, 0.47])
    link.payload = {"detections": [_detection(uv_of("motor_plate", T_a)), _detection(uv_of("idler_pulley", T_b))]}
    xy_b, info = loc("idler_pulley", 1, T_b)
    assert xy_b is not None, info
    assert np.linalg.norm(xy_b - T_b[:2, 3]) < 0.005 and np.linalg.norm(xy_b - T_a[:2, 3]) > 0.05
    loc.picked("motor_plate")  # gone from the tray: a detection there is a new part's
    link.payload = {"detections": [_detection(uv_of("motor_plate", T_a))]}
    T_c = present("shaft_spacer", T_a[:2, 3])
    xy_c, _ = loc("shaft_spacer", 2, T_c)
    assert xy_c is not None
