"""The in-process locator: a presented part found by the camera arm's hand-eye camera, seeded by its tray pocket.

ROS-free (arcell.cell.executor's :class:`~arcell.cell.executor.Locate`, over any port that offers ``camera(name)
-> (K (3, 3), T_cam (4, 4) world_T_optical)`` and ``image(name) -> (h, w, 3) uint8``: ``DirectPort`` does). A
kitting cell knows which pocket of the tray it filled and the orientation the pocket holds a part in: that is
the prior (:meth:`PocketLocator.presentation_yaw`, told by the executor when it presents the part). Where the
part really lies differs from it (the holder's play: a few mm, a few degrees). The look: the camera arm hovers
over the pocket and looks down (arcell.perception.hand_eye.look), the part's mesh is matched to its silhouette
in the image (turn and shift on the table; a part round about the vertical by its shift alone), and the pick
aims at the measured pose. A look that does not find the part (not in view, the silhouette not matching: a
part moved out of its pocket) returns None: the executor does not pick at the pocket (no nominal fallback).

The simulator's part pose (the executor's ``T_tray``) is read for nothing but its height, as the Locate
protocol allows; the pocket's prior has the same height (the holder's post).
"""

from __future__ import annotations

import logging

import numpy as np

from arcell.cell import assembly as asm

log = logging.getLogger(__name__)


def camera_mover(port, arm: str, speed: float = 0.25):
    """``move_camera(T_cam_wanted (4, 4), T_cam_now (4, 4)) -> bool``: the arm moved so that the camera it carries
    (at T_cam_now now) comes to T_cam_wanted (arcell.perception.hand_eye.look's argument). An unreachable pose
    (the port's planner raising) is False."""
    from arcell.cell.graph import LinkError

    def move_camera(T_cam_wanted, T_cam_now) -> bool:
        T_ee_cam = np.linalg.inv(port.ee_pose(arm)) @ np.asarray(T_cam_now, float)
        try:
            return bool(port.move(arm, np.asarray(T_cam_wanted, float) @ np.linalg.inv(T_ee_cam), linear=False,
                                  speed=speed))
        except LinkError as exc:
            log.info("hand-eye view not reached: %s", exc)
            return False

    return move_camera


class PocketLocator:
    """Locate (arcell.cell.executor) by the hand-eye look seeded by the part's tray pocket.

    ``port``: the cell port (``camera``, ``image``, ``ee_pose``, ``move``, ``home``, ``home_pose``); ``product``:
    the meshes; ``lift``: the holder's post height (ExecParams.lift); ``camera_arm``: the arm that carries the
    hand-eye camera. ``looks`` keeps every look's figures (part, found, why / iou, turn_deg, shift_mm)."""

    camera = "hand_eye"

    def __init__(self, port, product, lift: float = 0.02, camera_arm: str = "right"):
        self.port, self.product, self.lift, self.arm = port, product, float(lift), camera_arm
        self.pocket: dict[str, np.ndarray] = {}  # part -> (4, 4) the pose its pocket holds it in (the prior)
        self.looks: list[dict] = []
        self._shaded = None  # arcell.perception.hand_eye.ShadedTemplates, made at the first look that needs it

    def set_product(self, product) -> None:
        self.product = product

    # the executor's hooks --------------------------------------------------------------------------
    def presentation_yaw(self, part_id: str, R_world, slot_pose) -> float:
        """The executor presents ``part_id`` in the pocket at ``slot_pose`` in orientation ``R_world``: the prior.
        The holder is not turned (0 rad): the hand-eye camera sees the part from above whatever its azimuth."""
        self.pocket[part_id] = asm.tray_presentation(self.product, part_id, R_world, slot_pose, lift=self.lift)
        return 0.0

    def turned(self, part_id: str, angle: float) -> None:
        """The holder turned the part by ``angle`` rad about the vertical (the executor's second look)."""
        from arcell.perception.hand_eye import part_centre, turned

        T = self.pocket.get(part_id)
        if T is not None:
            self.pocket[part_id] = turned(T, part_centre(self.product.part(part_id).mesh.vertices, T), angle)

    def __call__(self, part_id: str, slot: int, T_tray, look: int = 0) -> tuple[np.ndarray | None, dict]:
        """(xy (2,) | None, info): info has ``T`` (4, 4) and ``R`` (3, 3), the measured pose, ``azimuth``
        'hand_eye' and ``hand_eye`` (the look's figures); None with info['why'] when the look did not find it."""
        from arcell.perception import hand_eye as he

        rec: dict = {"part": part_id, "look": look, "found": False}
        self.looks.append(rec)
        prior = self.pocket.get(part_id)
        if prior is None:
            rec["why"] = "no pocket prior (the part was not presented in a pocket)"
            return None, rec
        prior = prior.copy()
        prior[2, 3] = float(np.asarray(T_tray)[2, 3])  # the height (the protocol's one read of T_tray)
        mesh = self.product.part(part_id).mesh
        fold = he.vertical_symmetry(mesh.vertices, mesh.faces, prior[:3, :3])
        if self._shaded is None:
            self._shaded = he.ShadedTemplates()
        port, arm = self.port, self.arm

        def camera():
            return port.camera(self.camera)

        def image():
            return port.image(self.camera)

        try:
            T, info = he.look(mesh.vertices, mesh.faces, prior, fold, camera, image, camera_mover(port, arm),
                              np.asarray(port.home_pose(arm), float)[:2, 3], shaded=self._shaded,
                              position_only=fold == 0)
        finally:
            port.home(arm)
        figures = {k: info[k] for k in ("why", "iou", "turn_deg", "shift_mm", "distance_m", "shaded") if k in info}
        rec.update(fold=fold, **figures)
        if T is None:
            rec["why"] = f"the hand-eye look did not find {part_id} at its pocket: {info.get('why', '?')}"
            return None, rec
        rec["found"] = True
        T = np.asarray(T, float)
        return T[:2, 3].copy(), {**rec, "T": T, "R": T[:3, :3].copy(), "azimuth": "hand_eye",
                                 "hand_eye": {"source": "hand-eye look seeded by the tray pocket", **figures}}

    def close(self) -> None:
        if self._shaded is not None:
            self._shaded.close()
            self._shaded = None
