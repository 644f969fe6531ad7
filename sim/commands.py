"""Cell commands beyond the plain topics: queries, motion planning by the simulator's IK, assembly primitives.

The cell_sim node serves these through one standard service (diagnostic_msgs/AddDiagnostics carrying
an ``arcell.cell_command/1`` JSON request; the reply's message is ``arcell.cell_command_result/1``),
so that an executor in another process can drive the cell with the same operations as
``arcell.cell.executor.DirectPort`` does in-process. Nothing here steps physics: motion is planned
here and executed by sending the returned joint path as a ``trajectory_msgs/JointTrajectory``.

Every handler raises ValueError with a reason on bad input; the node answers success=False with it.
"""

from __future__ import annotations

import math

import numpy as np

from arcell.frames import as_pose
from sim.assembly import Assembly
from sim.cell import Cell
from sim.controller import SkillController, insert_params_from_dict
from sim.names import CAMERAS

OPS_QUERY = ("part_pose", "part_poses", "ee_pose", "home_pose", "in_hand", "jig_top", "tray_slot", "tray_slots", "grasped", "held_parts", "part_ids",
             "plan_move", "arm_status", "camera", "sim_time", "snapshot", "watch_contacts", "peak_contact", "touching",
             "hand_pose", "physics")
OPS_PRIMITIVE = ("hold_in_tray", "release_from_tray", "set_base", "join", "fasten", "unfasten", "forget",
                 "set_arm_contact", "settle_grip", "unsettle_grip", "place", "place_all", "rebase", "spawn", "reset_assembly")
# the arm's controller (sim.controller): one streamed servo target, and the compliant insertion skill run
# lock-step with the physics (started here, polled with skill_status)
OPS_CONTROL = ("servo", "skill_insert", "skill_status", "skill_cancel")
OPS = OPS_QUERY + OPS_PRIMITIVE + OPS_CONTROL
REACH_BOUND_M = 1.5  # no point farther than this from an arm's base is in its reach (checked before IK)
REACH_TOL_M = 0.01  # a plan_move whose IK ends farther than this from the target is refused


def plan_move(cell: Cell, arm: str, T_world_ee, linear: bool = False, speed: float = 0.1,
              step_m: float = 0.005) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Joint path (names, (k, 7) positions, (k,) times from now) to T_world_ee: Cell.plan_path, the path
    Cell.move_arm_* follow, for an arm that is commanded with a JointTrajectory."""
    T = as_pose(T_world_ee, "T_world_ee")
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError("speed must be a finite number > 0")
    if arm not in cell.arms:
        raise ValueError(f"unknown arm {arm!r} (have {sorted(cell.arms)})")
    base = np.asarray(cell.client.getBasePositionAndOrientation(cell.arms[arm].body)[0])
    far = float(np.linalg.norm(T[:3, 3] - base))
    if far > REACH_BOUND_M:  # no IK for a point the arm cannot possibly reach
        raise ValueError(f"plan_move target is {far:.3g} m from the {arm} arm's base, beyond its reach "
                         f"(Panda: 0.855 m from the shoulder, {REACH_BOUND_M:g} m bound): unreachable")
    q, times = cell.plan_path(arm, T, linear=linear, speed=speed, step_m=step_m)
    end = cell.fk(arm, q[-1])
    miss = float(np.linalg.norm(end[:3, 3] - T[:3, 3]))
    if miss > REACH_TOL_M:
        raise ValueError(f"plan_move target is unreachable for the {arm} arm: the best joint solution ends "
                         f"{miss * 1e3:.0f} mm from it (tolerance {REACH_TOL_M * 1e3:g} mm)")
    return list(cell.arms[arm].joint_names), q, times


def snapshot_png(cell: Cell, eye=None, target=None, width: int = 480, height: int = 360) -> str:
    """A view of the jig (default: from the front, above the table) as a base64 PNG, for run reports.

    Rendered in the physics process with TinyRenderer (a fraction of a second), not on a camera topic.
    """
    import base64

    import cv2
    import pybullet as pb

    from sim.cameras import CameraModel, look_at, view_matrix

    jig = cell.jig_top_pose()[:3, 3]
    target = np.asarray(target if target is not None else jig + [0.0, 0.0, 0.03], dtype=float)
    eye = np.asarray(eye if eye is not None else jig + [0.26, -0.19, 0.19], dtype=float)
    if target.shape != (3,) or eye.shape != (3,) or not (np.all(np.isfinite(eye)) and np.all(np.isfinite(target))):
        raise ValueError("snapshot eye and target must be 3 finite numbers each")
    f = 0.9 * width
    m = CameraModel(width=width, height=height, fx=f, fy=f, cx=width / 2, cy=height / 2,
                    near=cell.params.camera_near, far=cell.params.camera_far)
    _, _, rgba, _, _ = cell.client.getCameraImage(width, height, view_matrix(look_at(eye, target)),
                                                  m.projection_matrix(), renderer=pb.ER_TINY_RENDERER,
                                                  flags=pb.ER_NO_SEGMENTATION_MASK)
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3]
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("PNG encoding failed")
    return base64.b64encode(buf.tobytes()).decode()


class CommandServer:
    """Executes cell command requests (dicts) on one Cell; keeps the assembly book-keeping."""

    def __init__(self, cell: Cell):
        self.cell = cell
        self.assembly = Assembly(cell)
        self.controller = SkillController(cell)  # whoever steps the cell calls controller.before_step()

    def reset(self) -> None:
        self.controller.cancel()
        self.assembly = Assembly(self.cell)

    def part_removed(self, part_id: str) -> None:
        """Call before the cell removes a part (holders and fasteners go with it)."""
        try:
            self.assembly.forget(part_id)
        except Exception:  # noqa: BLE001 - the part may never have been in the assembly
            pass

    # ------------------------------------------------------------------ helpers
    def _part(self, req: dict) -> str:
        pid = req.get("part")
        if not isinstance(pid, str) or pid not in self.cell.part_ids():
            raise ValueError(f"unknown part {pid!r}")
        return pid

    def _arm(self, req: dict) -> str:
        arm = req.get("arm")
        if arm not in self.cell.arms:
            raise ValueError(f"unknown arm {arm!r} (have {sorted(self.cell.arms)})")
        return arm

    @staticmethod
    def _pose(req: dict, key: str = "pose") -> np.ndarray:
        if key not in req:
            raise ValueError(f"missing {key!r}")
        T = np.asarray(req[key], dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"{key!r} must be a finite 4x4 matrix")
        return as_pose(T, key)

    @staticmethod
    def _vec3(req: dict, key: str) -> np.ndarray:
        v = np.asarray(req.get(key, ()), dtype=np.float64)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ValueError(f"{key!r} must be 3 finite numbers")
        return v

    def _control(self, op: str, req: dict) -> dict:
        ctl = self.controller
        if op == "skill_status":
            return ctl.status()
        if op == "skill_cancel":
            return {"cancelled": ctl.cancel()}
        arm = self._arm(req)
        if op == "servo":
            if ctl.busy:
                raise ValueError(f"servo refused: the controller runs an insertion on the {ctl.status()['arm']} arm")
            return {"targets": self.cell.servo_ee(arm, self._pose(req)).tolist()}
        tip = req.get("tip_offset")
        if isinstance(tip, bool) or not isinstance(tip, (int, float)):
            raise ValueError("skill_insert needs tip_offset (m, a number)")
        watched = self._part(req) if req.get("part") is not None else None
        job = ctl.start(arm, self._vec3(req, "entry"), self._vec3(req, "axis"), float(tip),
                        insert_params_from_dict(req.get("skill_params", {})), watched=watched)
        return {"id": job}

    # ------------------------------------------------------------------ dispatch
    def handle(self, req: dict) -> dict:
        op = req.get("op")
        if op not in OPS:
            raise ValueError(f"unknown op {op!r} (ops: {', '.join(OPS)})")
        c, a = self.cell, self.assembly
        if op == "part_pose":
            return {"pose": c.part_pose(self._part(req)).tolist()}
        if op == "ee_pose":
            return {"pose": c.ee_pose(self._arm(req)).tolist()}
        if op == "home_pose":  # grasp-frame pose of the arm's home joints
            return {"pose": c.fk(self._arm(req), c.params.arm_home).tolist()}
        if op == "part_poses":  # every part at the same instant
            return {"poses": {pid: c.part_pose(pid).tolist() for pid in c.part_ids()}}
        if op == "in_hand":  # hand and part at the same instant: the part's pose in the grasp frame
            T = np.linalg.inv(c.ee_pose(self._arm(req))) @ c.part_pose(self._part(req))
            return {"pose": T.tolist()}
        if op == "jig_top":
            return {"pose": c.jig_top_pose().tolist(), "radius": float(c.params.jig_radius)}
        if op == "tray_slot":
            i = req.get("index")
            n = c.params.tray_rows * c.params.tray_cols
            if not isinstance(i, int) or not 0 <= i < n:
                raise ValueError(f"tray slot index must be an integer in [0, {n}), got {i!r}")
            return {"pose": c.tray_slot_pose(i).tolist()}
        if op == "tray_slots":
            return {"n": int(c.params.tray_rows * c.params.tray_cols)}
        if op == "grasped":
            return {"part": c.grasped_part(self._arm(req))}
        if op == "held_parts":
            return {"parts": list(c.held_parts())}
        if op == "part_ids":
            return {"ids": list(c.part_ids())}
        if op == "sim_time":
            return {"t": float(c.time_s)}
        if op == "hand_pose":  # the wrist's frame (the wrench's frame: /cell/<arm>/wrench) and the ee's, one instant
            arm = self._arm(req)
            return {"pose": c.hand_pose(arm).tolist(), "ee": c.ee_pose(arm).tolist()}
        if op == "physics":  # how the cell simulates contact (the executor's path needs friction grasps)
            P = c.params
            return {"grasp_model": P.grasp_model, "part_collision": P.part_collision, "physics_hz": int(P.physics_hz)}
        if op in OPS_CONTROL:
            return self._control(op, req)
        if op == "watch_contacts":  # start recording a part's peak contact force (a wrist F/T stand-in)
            c.watch_contacts(self._part(req))
            return {"watching": req["part"]}
        if op == "touching":  # the parts in contact with this one (contact query)
            return {"parts": c.touching(self._part(req))}
        if op == "peak_contact":
            return {"force_n": c.peak_contact_force(self._part(req), stop=bool(req.get("stop", False)))}
        if op == "camera":
            cam = req.get("camera")
            if cam not in CAMERAS:
                raise ValueError(f"unknown camera {cam!r}")
            w, h, fx, fy, cx, cy = c.intrinsics(cam)
            return {"pose": c.camera_pose(cam).tolist(), "width": w, "height": h, "K": [fx, fy, cx, cy]}
        if op == "snapshot":
            return {"png_b64": snapshot_png(c, req.get("eye"), req.get("target"))}
        if op == "plan_move":
            arm = self._arm(req)
            names, q, t = plan_move(c, arm, self._pose(req), linear=bool(req.get("linear", False)),
                                    speed=float(req.get("speed", 0.1)))
            return {"names": names, "positions": q.tolist(), "times": t.tolist(), "duration": float(t[-1])}
        if op == "arm_status":
            arm = self._arm(req)
            arm_obj = c.arms[arm]
            speed = max(abs(s[1]) for s in c.client.getJointStates(arm_obj.body, arm_obj.joints))
            out = {"active": bool(c.trajectory_active(arm)), "speed": float(speed)}
            if "pose" in req:
                out["error"] = float(np.linalg.norm(c.ee_pose(arm)[:3, 3] - self._pose(req)[:3, 3]))
            return out
        # ------------------------------------------------------------ primitives
        if op == "reset_assembly":
            self.reset()
        elif op == "place":
            c.set_part_pose(self._part(req), self._pose(req))
        elif op == "place_all":  # several parts in one go: no physics step between them
            poses = req.get("poses")
            if not isinstance(poses, dict) or not poses:
                raise ValueError("place_all needs poses: {part id: 4x4}")
            checked = {self._part({"part": k}): self._pose({"pose": v}) for k, v in poses.items()}
            for pid, T in checked.items():
                a.release_from_tray(pid)
                c.set_part_pose(pid, T)
            if req.get("grip"):  # held where it was put, in the same physics step
                a.hold_in_tray(self._part({"part": req["grip"]}))
        elif op == "rebase":
            poses = req.get("poses")
            if not isinstance(poses, dict) or not poses:
                raise ValueError("rebase needs poses: {part id: 4x4}")
            checked = {self._part({"part": k}): self._pose({"pose": v}) for k, v in poses.items()}
            a.rebase(self._part(req), checked)
            if req.get("grip"):
                a.hold_in_tray(self._part({"part": req["grip"]}))
        elif op == "spawn":  # spawn and (hold) put it in a tray holder in the same physics step
            pid = req.get("part")
            if not isinstance(pid, str) or not pid:
                raise ValueError("spawn needs a part id")
            if not isinstance(req.get("mesh"), str):
                raise ValueError("spawn needs a mesh file")
            mass = req.get("mass")
            if mass is not None and not (isinstance(mass, (int, float)) and math.isfinite(mass) and mass > 0):
                raise ValueError(f"spawn: mass must be a number > 0 kg, got {mass!r}")
            c.spawn_part(pid, req["mesh"], self._pose(req), mass=None if mass is None else float(mass))
            if req.get("hold", False):
                a.hold_in_tray(pid)
            if req.get("join", False):  # a scripted placement: joins the assembly where it was put
                a.fasten(pid)
        elif op == "fasten":
            to = req.get("to")
            if to is not None:
                self._part({"part": to})
            elif not a.members:
                raise ValueError("fasten: no base part set (set_base first) and no 'to'")
            a.fasten(self._part(req), to)
        elif op in ("set_arm_contact",):
            a.set_arm_contact(self._arm(req), bool(req.get("enabled", True)))
        elif op == "settle_grip":
            a.settle_grip(self._arm(req))
        elif op == "unsettle_grip":
            a.unsettle_grip(self._arm(req), self._part(req))
        else:  # one-part primitives
            getattr(a, op)(self._part(req))
        return {"members": list(a.members)}
