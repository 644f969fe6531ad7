"""Fixing validated in the simulated cell: placement (§4.6.3, Fig 4.5) and holding (§4.6.4, Fig 4.6, 4.9).

Placement: the gripper holds the part in a posture above the vented jig, lowers it and presses it
into the compliant bed; the vacuum goes on while it is pressed (§4.4: "in a state of pushing the part
onto the jig, the part is fixed ... by evacuating air"), the gripper opens and retreats. The posture
is kept when, after settling, the part is still held and its up axis is within ``max_tilt_deg`` of
the jig's.

Holding: the dissertation's jig stands free on a force plate; the gripper pushes the fixed part along
a 70 mm line and the trial succeeds when the jig is carried >= 63 mm, i.e. the part did not move on the
jig. The simulated jig is fixed to the table, so the push is reproduced in the jig's frame: while the
part holds, the gripper presses on it with the force it takes to carry the jig over the plate
(``Cell.push`` applies it at the gripper's contact point; the jig's holding model counts it):
``(m_jig + m_part) (mu_plate g + a)`` while the gripper brings the jig up to the push speed v over
``accel_distance`` (a = v^2 / (2 accel_distance)), then ``(m_jig + m_part) mu_plate g`` for the rest of
the 70 mm stroke. v follows from the text: the jig overshot by 78.2 - 70 = 8.2 mm after the gripper
stopped, v = sqrt(2 mu_plate g 8.2 mm) = 0.28 m/s at mu_plate = 0.5. Success: the part is not dislodged
and moved less than ``push_distance - carried_min`` relative to the jig; the distance the jig is carried
is the stroke while the part holds (the stroke up to the break-out otherwise).

Push directions (the figure's a, b, c are not given in the text; defined here so that they are
reproducible): horizontal, along the posture's thinnest horizontal extent (the axis it tips over
most easily), at ``push_heights`` = (a) 0.8, (b) 0.5, (c) 0.2 of the part's height above the bed.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import trimesh

from arcell.fixing.planner import FixingPlan, rotation_up
from arcell.frames import AXES, angle_between
from arcell.params import doc

log = logging.getLogger(__name__)

G0 = 9.81
# Fig 4.5: the motor on its side (P1) or its bottom (P2); the plate with the hole's back (P1) or
# front (P4) side up, on its bottom edge (P2) or side edge (P3). Values: the product axis that is up.
MOTOR_POSTURES = {"P1": "+x", "P2": "+z"}
PLATE_POSTURES = {"P1": "-z", "P2": "+y", "P3": "+x", "P4": "+z"}
PUSH_DIRECTIONS = ("a", "b", "c")
_TIP_BELOW_EE = 0.0113  # m: Panda fingertips reach this far past the grasp target along the approach
_GRASP_WIDTH_MAX = 0.07  # m: widest part the open fingers take


@dataclass(frozen=True)
class ValidationParams:
    """Settings of the placement and holding experiments in the sim."""

    placement_trials: int = doc("trials per posture (§4.6.3: 10)", default=10)
    gripper_force: float = doc("N, finger force when placing: a gentle grip (the squeeze at release counts as jig load)", default=3.0)
    holding_trials: int = doc("trials per posture and direction (§4.6.4: 5)", default=5)
    push_distance: float = doc("m, push stroke (§4.6.4: 70 mm)", default=0.070)
    carried_min: float = doc("m, success when the jig is carried at least this far (90 % of 70 mm)", default=0.063)
    push_speed: float = doc("m/s, gripper speed along the stroke (8.2 mm overshoot at mu 0.5)", default=0.28)
    accel_distance: float = doc("m, stroke over which the gripper brings the jig up to push_speed", default=0.010)
    jig_mass: float = doc("kg, the free jig the gripper carries (450 g beads, membrane, base)", default=1.0)
    plate_friction: float = doc("friction of the jig base on the force plate", default=0.5)
    push_heights: tuple[float, ...] = doc("push height / part height for directions a, b, c", default=(0.8, 0.5, 0.2))
    max_tilt_deg: float = doc("posture kept: up axis within this of the jig's", default=10.0)
    place_xy_noise: float = doc("m, placement offset noise (uniform, each axis)", default=0.004)
    place_yaw_noise_deg: float = doc("deg, placement yaw noise (uniform)", default=20.0)
    press_depth: float = doc("m, how far the gripper presses the part into the vented bed", default=0.002)
    lift: float = doc("m, height above the bed the part is grasped at", default=0.06)
    vacuum_before_release: bool = doc("vacuum on while the gripper still presses (§4.4); false: release first", default=True)
    open_time: float = doc("s the fingers take to open before the arm retreats", default=0.3)
    arm: str = doc("arm that places and pushes", default="left")
    seed: int = doc("random seed", default=0)

    def __post_init__(self) -> None:
        if self.placement_trials < 0 or self.holding_trials < 0:
            raise ValueError("trial counts must be >= 0")
        if not 0 < self.carried_min <= self.push_distance:
            raise ValueError("need 0 < carried_min <= push_distance")
        if len(self.push_heights) != len(PUSH_DIRECTIONS) or not all(0 < h <= 1 for h in self.push_heights):
            raise ValueError("push_heights must be 3 fractions in (0, 1]")
        for name in ("push_speed", "accel_distance", "jig_mass", "plate_friction", "max_tilt_deg", "lift",
                     "gripper_force"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")

    @property
    def push_duration(self) -> float:
        return self.push_distance / self.push_speed


@dataclass(frozen=True)
class Posture:
    """A part (or a fixed group of parts, merged) with the product axis ``up`` pointing up."""

    label: str
    parts: tuple[str, ...]
    up: str

    @property
    def name(self) -> str:
        return f"{'+'.join(self.parts)} {self.label}"


def merged_mesh(product, parts) -> tuple[trimesh.Trimesh, float]:
    """The parts' meshes in the product frame as one mesh, and their total mass (kg)."""
    meshes = [product.part(p).mesh_in_product() for p in parts]
    mesh = meshes[0] if len(meshes) == 1 else trimesh.util.concatenate(meshes)
    return mesh, float(sum(product.part(p).resolved_mass for p in parts))


def jig_pose(mesh: trimesh.Trimesh, up: str, T_jig_top: np.ndarray, height: float = 0.0,
             xy=(0.0, 0.0), yaw: float = 0.0) -> np.ndarray:
    """(4, 4) world pose of a product-frame mesh turned so ``up`` is up, its lowest point ``height``
    above the bed and its bounding-box centre over the jig centre + xy, turned by yaw about z."""
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ rotation_up(up)
    v = mesh.vertices @ T[:3, :3].T
    lo, hi = v.min(axis=0), v.max(axis=0)
    T[:3, 3] = [xy[0] - (lo[0] + hi[0]) / 2, xy[1] - (lo[1] + hi[1]) / 2, height - lo[2]]
    return np.asarray(T_jig_top, dtype=np.float64) @ T


def _extent(cell, pid: str) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (3,) of a spawned part's mesh in the jig frame now."""
    T = np.linalg.inv(cell.jig_top_pose()) @ cell.part_pose(pid)
    v = cell.part_mesh(pid).vertices @ T[:3, :3].T + T[:3, 3]
    return v.min(axis=0), v.max(axis=0)


def _tilt_deg(cell, pid: str, up_local: np.ndarray) -> float:
    R = (np.linalg.inv(cell.jig_top_pose()) @ cell.part_pose(pid))[:3, :3]
    return float(np.degrees(angle_between(R @ up_local, AXES["+z"])))


def _clear(cell) -> None:
    cell.set_vacuum(False)
    for arm in ("left", "right"):
        cell.set_gripper(arm, False)
    for pid in list(cell.part_ids()):
        cell.remove_part(pid)


def _ee_down(pos, grasp_axis_xy) -> np.ndarray:
    """Grasp-target pose: approach (z) straight down, fingers closing along the horizontal grasp axis."""
    y = np.array([grasp_axis_xy[0], grasp_axis_xy[1], 0.0])
    y /= np.linalg.norm(y)
    z = np.array([0.0, 0.0, -1.0])
    x = np.cross(y, z)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, pos
    return T


def place_trial(cell, product, posture: Posture, params: ValidationParams, rng: np.random.Generator) -> dict:
    """Grasp, place on the vented jig, press, vacuum, release (§4.6.3). Returns a record with 'kept'."""
    _clear(cell)
    mesh, mass = merged_mesh(product, posture.parts)
    T_top = cell.jig_top_pose()
    xy = rng.uniform(-params.place_xy_noise, params.place_xy_noise, size=2)
    yaw = math.radians(rng.uniform(-params.place_yaw_noise_deg, params.place_yaw_noise_deg))
    T_w = jig_pose(mesh, posture.up, T_top, params.lift, xy, yaw)
    v = mesh.vertices @ T_w[:3, :3].T + T_w[:3, 3]
    lo, hi = v.min(axis=0), v.max(axis=0)
    h = hi[2] - lo[2]
    # grasp across the narrower horizontal extent of the turned part
    c, s = math.cos(yaw), math.sin(yaw)
    axes = [np.array([c, s]), np.array([-s, c])]
    R_top = np.linalg.inv(T_top)[:3, :3]
    vj = v @ R_top.T
    widths = [float(np.ptp(vj[:, :2] @ a)) for a in axes]
    k = int(np.argmin(widths))
    if widths[k] > _GRASP_WIDTH_MAX:
        return {"kept": False, "reason": f"{widths[k] * 1e3:.0f} mm is too wide for the gripper"}
    g = min(max(h / 2, _TIP_BELOW_EE + 0.0005), h + _TIP_BELOW_EE - 0.003)  # fingertips on the part
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2] + g])
    arm = params.arm
    T_ee = _ee_down(centre, T_top[:3, :2] @ axes[k])
    cell.move_arm_to(arm, T_ee @ _tz(-0.05))
    cell.move_arm_linear(arm, T_ee, speed=0.1)
    pid = "fixed"
    cell.spawn_part(pid, mesh, T_w, mass=mass)
    cell.push(pid, [0.0, 0.0, mass * G0], None, duration=0.5)  # float until the fingers hold it
    cell.set_gripper(arm, True)
    for _ in range(30):
        cell.step(4)
        if cell.grasped_part(arm) == pid:
            break
    if cell.grasped_part(arm) != pid:
        return {"kept": False, "reason": "grasp failed"}
    down = T_ee.copy()
    down[2, 3] -= params.lift + params.press_depth
    cell.move_arm_linear(arm, down, speed=0.05)
    if params.vacuum_before_release:
        cell.set_vacuum(True)
        cell.step(12)
        cell.set_gripper(arm, False)
        cell.step(int(params.open_time / cell.params.dt))
    else:
        cell.set_gripper(arm, False)
        cell.step(60)
        cell.set_vacuum(True)
    cell.move_arm_linear(arm, down @ _tz(-0.08), speed=0.2)
    cell.step(int(0.5 / cell.params.dt))
    up_local = np.linalg.inv(T_w[:3, :3]) @ T_top[:3, 2]
    tilt = _tilt_deg(cell, pid, up_local)
    held = pid in cell.held_parts()
    kept = held and tilt <= params.max_tilt_deg
    return {"kept": bool(kept), "held": bool(held), "tilt_deg": tilt,
            "reason": "" if kept else ("not held" if not held else f"tilted {tilt:.0f} deg")}


def _tz(dz: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = dz
    return T


def fix_on_jig(cell, product, posture: Posture, params: ValidationParams, rng: np.random.Generator) -> str:
    """Put the part in its posture on the bed, pressed in, and evacuate (placement without the arm)."""
    _clear(cell)
    mesh, mass = merged_mesh(product, posture.parts)
    xy = rng.uniform(-params.place_xy_noise, params.place_xy_noise, size=2)
    T_w = jig_pose(mesh, posture.up, cell.jig_top_pose(), 0.0005, xy)
    pid = "fixed"
    cell.spawn_part(pid, mesh, T_w, mass=mass)
    cell.push(pid, [0.0, 0.0, -10.0], None, duration=0.1)  # pressed into the vented bed
    cell.step(int(0.1 / cell.params.dt))
    cell.set_vacuum(True)
    cell.step(12)
    return pid


def push_trial(cell, product, posture: Posture, direction: str, params: ValidationParams,
               rng: np.random.Generator) -> dict:
    """§4.6.4: push the fixed part along the 70 mm line from ``direction``; record success and carry."""
    pid = fix_on_jig(cell, product, posture, params, rng)
    if pid not in cell.held_parts():
        return {"success": False, "carried_mm": 0.0, "force": 0.0, "mode": "not held"}
    lo, hi = _extent(cell, pid)
    # the axis it tips over most easily: its thinner horizontal extent
    u = np.array([1.0, 0.0]) if (hi[0] - lo[0]) <= (hi[1] - lo[1]) else np.array([0.0, 1.0])
    frac = params.push_heights[PUSH_DIRECTIONS.index(direction)]
    h = hi[2] - lo[2]
    z = lo[2] + frac * h + rng.uniform(-0.001, 0.001)
    back = float(np.min(_horizontal_points(cell, pid, z) @ u))  # gripper meets the part here
    centre = (lo[:2] + hi[:2]) / 2
    p_jig = np.array([centre[0] * (1 - abs(u[0])) + back * u[0], centre[1] * (1 - abs(u[1])) + back * u[1], z])
    T_top = cell.jig_top_pose()
    point = (T_top @ np.append(p_jig, 1.0))[:3]
    m = params.jig_mass + cell.part_mass(pid)
    accel = params.push_speed ** 2 / (2 * params.accel_distance)
    f_peak = m * (params.plate_friction * G0 + accel)
    f_slide = m * params.plate_friction * G0
    t_acc = min(2 * params.accel_distance / params.push_speed, params.push_duration)
    u_w = T_top[:3, :2] @ u
    start = cell.part_pose(pid)
    dt = cell.params.dt
    broke_at = None
    t = 0.0
    for f, duration in ((f_peak, t_acc), (f_slide, params.push_duration - t_acc)):
        if duration <= 0 or broke_at is not None:
            continue
        cell.push(pid, f * u_w, point, duration=duration, max_travel=params.push_distance)
        n = int(math.ceil(duration / dt))
        for k in range(0, n, 2):
            cell.step(2)
            if broke_at is None and pid in cell.dislodged_parts():
                broke_at = t + (k + 2) * dt
        t += n * dt
    cell.step(int(0.3 / dt))
    moved = float(np.linalg.norm(cell.part_pose(pid)[:3, 3] - start[:3, 3]))
    held = broke_at is None and pid in cell.held_parts()
    slack = params.push_distance - params.carried_min
    success = held and moved < slack
    carried = params.push_distance if success else min(params.push_distance,
                                                        params.push_speed * (broke_at or 0.0))
    return {"success": bool(success), "carried_mm": carried * 1e3, "force": f_peak,
            "mode": cell.dislodged_parts().get(pid, "" if success else "moved"), "moved_mm": moved * 1e3}


def _horizontal_points(cell, pid: str, z: float) -> np.ndarray:
    """(k, 2) jig-frame xy of the part's vertices near height z (all vertices if none are near)."""
    T = np.linalg.inv(cell.jig_top_pose()) @ cell.part_pose(pid)
    v = cell.part_mesh(pid).vertices @ T[:3, :3].T + T[:3, 3]
    near = v[np.abs(v[:, 2] - z) < 0.004]
    return (near if len(near) else v)[:, :2]


def default_postures(product) -> dict[str, list[Posture]]:
    """Fig 4.5 postures of the motor and the plate of motor_plate_bolts."""
    return {
        "motor": [Posture(k, ("motor",), up) for k, up in MOTOR_POSTURES.items()],
        "plate": [Posture(k, ("plate",), up) for k, up in PLATE_POSTURES.items()],
    }


def run_placement(cell, product, postures: list[Posture], params: ValidationParams) -> dict[str, dict]:
    """posture name -> {kept, trials, records}."""
    rng = np.random.default_rng(params.seed)
    out = {}
    for pz in postures:
        recs = [place_trial(cell, product, pz, params, rng) for _ in range(params.placement_trials)]
        out[pz.name] = {"posture": pz, "kept": sum(r["kept"] for r in recs), "trials": len(recs), "records": recs}
        log.info("placement %s: %d/%d", pz.name, out[pz.name]["kept"], len(recs))
    return out


def run_holding(cell, product, postures: list[Posture], params: ValidationParams,
                directions=PUSH_DIRECTIONS) -> dict[tuple[str, str], dict]:
    """(posture name, direction) -> {success, trials, force, carried_mm, records} (Fig 4.9)."""
    rng = np.random.default_rng(params.seed + 1)
    out = {}
    for pz in postures:
        for d in directions:
            recs = [push_trial(cell, product, pz, d, params, rng) for _ in range(params.holding_trials)]
            out[(pz.name, d)] = {
                "posture": pz, "direction": d, "success": sum(r["success"] for r in recs), "trials": len(recs),
                "force": float(np.mean([r["force"] for r in recs])) if recs else 0.0,
                "carried_mm": float(np.mean([r["carried_mm"] for r in recs])) if recs else 0.0,
                "records": recs,
            }
    return out


def plan_postures(plan: FixingPlan) -> list[Posture]:
    """The posture of the fixed part(s) in each step of a fixing plan."""
    return [Posture(f"step {s.index} ({s.direction})", tuple(s.fixed_parts), s.up) for s in plan.steps]


def assembly_load_trial(cell, product, posture: Posture, params: ValidationParams, rng: np.random.Generator,
                        insert_force: float = 10.0, lateral: float = 0.2) -> dict:
    """The load a step puts on its fixed part: the moving part pressed down onto its top (insertion,
    screwing) with a lateral share ``lateral`` along its weak axis (misalignment). Held or not."""
    pid = fix_on_jig(cell, product, posture, params, rng)
    if pid not in cell.held_parts():
        return {"held": False, "mode": "not held"}
    lo, hi = _extent(cell, pid)
    u = np.array([1.0, 0.0, 0.0]) if (hi[0] - lo[0]) <= (hi[1] - lo[1]) else np.array([0.0, 1.0, 0.0])
    top = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2]])
    T_top = cell.jig_top_pose()
    f = T_top[:3, :3] @ (insert_force * (-AXES["+z"] + lateral * u))
    cell.push(pid, f, (T_top @ np.append(top, 1.0))[:3], duration=1.0, max_travel=params.push_distance)
    cell.step(int(1.2 / cell.params.dt))
    held = pid in cell.held_parts()
    return {"held": bool(held), "mode": cell.dislodged_parts().get(pid, "")}


# Fig 4.9 cells the text states (§4.6.4): 0 % for motor P2-a, plate P1-b, P2-a, P2-b; 100 % for the low
# postures motor P1-a, P1-b, plate P1-a, P1-c and for plate P2-c.
PAPER_FIG_4_9: dict[tuple[str, str], bool] = {
    ("motor P1", "a"): True, ("motor P1", "b"): True, ("motor P2", "a"): False,
    ("plate P1", "a"): True, ("plate P1", "b"): False, ("plate P1", "c"): True,
    ("plate P2", "a"): False, ("plate P2", "b"): False, ("plate P2", "c"): True,
}
LOW_POSTURES = ("motor P1", "plate P1")
TALL_POSTURES = ("motor P2", "plate P2")


def holding_postures(product) -> list[Posture]:
    """Fig 4.6: P1 and P2 of the motor and of the plate."""
    d = default_postures(product)
    return [p for p in d["motor"] + d["plate"] if p.label in ("P1", "P2")]


def qualitative_finding(holding: dict[tuple[str, str], dict]) -> tuple[bool, list[str]]:
    """Fig 4.9's finding: low postures hold from every direction; tall postures pushed high (a) fail."""
    ok, lines = True, []
    for (name, d), r in sorted(holding.items()):
        if name in LOW_POSTURES and r["success"] != r["trials"]:
            ok = False
            lines.append(f"low posture {name}-{d} held only {r['success']}/{r['trials']}")
        if name in TALL_POSTURES and d == "a" and r["success"] != 0:
            ok = False
            lines.append(f"tall posture {name} pushed high (a) held {r['success']}/{r['trials']}")
    return ok, lines


def compare_with_paper(holding: dict[tuple[str, str], dict]) -> list[tuple[str, str, bool, float]]:
    """(posture, direction, paper held, sim success rate) for the cells the text states."""
    out = []
    for (name, d), paper in PAPER_FIG_4_9.items():
        r = holding.get((name, d))
        if r is not None and r["trials"]:
            out.append((name, d, paper, r["success"] / r["trials"]))
    return out


def check_plan(cell, product, plan: FixingPlan, params: ValidationParams, trials: int = 3) -> list[dict]:
    """Each step's fixed posture in the sim: placement kept and held under the step's assembly load."""
    rng = np.random.default_rng(params.seed + 2)
    out = []
    for step, pz in zip(plan.steps, plan_postures(plan)):
        placed = [place_trial(cell, product, pz, params, rng) for _ in range(trials)]
        loaded = [assembly_load_trial(cell, product, pz, params, rng) for _ in range(trials)]
        out.append({"step": step.index, "posture": pz, "fixed_part": step.bottom_part, "direction": step.direction,
                    "kept": sum(r["kept"] for r in placed), "held": sum(r["held"] for r in loaded),
                    "trials": trials, "reasons": sorted({r.get("reason", "") for r in placed} - {""})})
    return out


def fig_4_5_label(part: str, up: str) -> str:
    """The Fig 4.5 label of a single part's posture, or '' if it is not one of them."""
    if part == "motor":  # axisymmetric: any side down is P1 (§4.6.3)
        return {"+z": "P2"}.get(up, "P1" if up[1] in "xy" else "")
    if part == "plate":
        return {"-z": "P1", "+z": "P4"}.get(up, "P2" if up[1] == "y" else "P3")
    return ""
