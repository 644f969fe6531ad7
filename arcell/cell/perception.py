"""Where the detector saw a part in the tray: a detection's box centre projected onto the tray plane."""

from __future__ import annotations

import numpy as np


def box_centre(det: dict) -> tuple[float, float] | None:
    c = det.get("bbox", {}).get("center", {}).get("position")
    if not c:
        return None
    return float(c["x"]), float(c["y"])


def pixel_to_plane(u: float, v: float, K, T_world_cam, plane_z: float) -> np.ndarray | None:
    """World (x, y) where the pixel's ray meets the plane z = plane_z (camera optical frame: z forward)."""
    fx, fy, cx, cy = K
    ray_cam = np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
    T = np.asarray(T_world_cam, dtype=float)
    ray = T[:3, :3] @ ray_cam
    o = T[:3, 3]
    if abs(ray[2]) < 1e-9:
        return None
    s = (plane_z - o[2]) / ray[2]
    if s <= 0:
        return None
    return (o + s * ray)[:2]


def box_to_table(detections: dict, camera: dict, near_xy, plane_z: float, max_dist: float = 0.06):
    """The detected box nearest ``near_xy`` (within ``max_dist`` m), as a world (x, y) on z = plane_z.

    detections : an arcell.detections/1 payload; camera : {pose (4x4 world), K [fx, fy, cx, cy]}.
    """
    best, best_d = None, max_dist
    for det in detections.get("detections", []):
        c = box_centre(det)
        if c is None:
            continue
        xy = pixel_to_plane(c[0], c[1], camera["K"], camera["pose"], plane_z)
        if xy is None:
            continue
        d = float(np.linalg.norm(xy - np.asarray(near_xy)[:2]))
        if d < best_d:
            best, best_d = xy, d
    return best
