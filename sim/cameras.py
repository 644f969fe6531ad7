"""Pinhole cameras for PyBullet: optical-frame poses, OpenGL view/projection matrices, depth decoding."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Optical frame (x right, y down, z forward) -> OpenGL camera frame (x right, y up, looks along -z).
_OPT_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics in px plus clipping planes in metres."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    near: float = 0.02
    far: float = 4.0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def projection_matrix(self) -> list[float]:
        """OpenGL projection (column-major, 16) that maps the optical frame to pixels of this K."""
        w, h, n, f = self.width, self.height, self.near, self.far
        P = np.array([
            [2 * self.fx / w, 0.0, 1.0 - 2 * self.cx / w, 0.0],
            [0.0, 2 * self.fy / h, 2 * self.cy / h - 1.0, 0.0],
            [0.0, 0.0, -(f + n) / (f - n), -2 * f * n / (f - n)],
            [0.0, 0.0, -1.0, 0.0],
        ])
        return P.flatten(order="F").tolist()

    def linear_depth(self, zbuf: np.ndarray) -> np.ndarray:
        """(h, w) OpenGL depth buffer in [0, 1] -> (h, w) float32 optical-axis depth in metres."""
        n, f = self.near, self.far
        z = np.asarray(zbuf, dtype=np.float64)
        return (f * n / (f - (f - n) * z)).astype(np.float32)

    def project(self, T_world_cam: np.ndarray, points: np.ndarray) -> np.ndarray:
        """points : (n, 3) world -> (n, 2) pixel coordinates (u right, v down)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        T = np.linalg.inv(T_world_cam)
        pc = pts @ T[:3, :3].T + T[:3, 3]
        return np.stack([self.fx * pc[:, 0] / pc[:, 2] + self.cx, self.fy * pc[:, 1] / pc[:, 2] + self.cy], axis=1)


def view_matrix(T_world_cam: np.ndarray) -> list[float]:
    """OpenGL view matrix (column-major, 16) of an optical-frame camera pose (4, 4)."""
    T = np.asarray(T_world_cam, dtype=np.float64) @ _OPT_TO_GL
    return np.linalg.inv(T).flatten(order="F").tolist()


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) world_T_optical of a camera at ``eye`` looking at ``target``; image 'up' is towards ``up``."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    if np.linalg.norm(z) < 1e-9:
        raise ValueError("camera eye and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("camera up vector is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T
