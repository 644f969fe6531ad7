"""Parameters of the simulated cell (the cell_sim node's parameters)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from arcell.params import doc

RENDERERS = ("tiny", "egl")
ROBOT_VISUALS = ("light", "full")


def _vec(name: str, value, n: int) -> None:
    if len(value) != n or not all(math.isfinite(float(v)) for v in value):
        raise ValueError(f"{name} must be {n} finite numbers, got {list(value)}")


@dataclass(frozen=True)
class CellParams:
    """Everything that shapes the simulated cell. Lengths in metres, angles in rad, masses in kg."""

    physics_hz: int = doc("physics steps per simulated second", default=240)
    solver_iterations: int = doc("most constraint-solver iterations a physics step (pybullet's default 50; it stops "
                                 "sooner once converged). A light part squeezed by heavy fingers needs more: a 2.35 g "
                                 "pair of bolts between 0.1 kg fingers at 40 N, 240 Hz, let the pads sink 1.7 mm "
                                 "into it at 50 and hold it at 1000", default=50)
    real_time: bool = doc("node: pace the simulation to wall-clock time (false: as fast as possible)", default=True)
    camera_rate_hz: float = doc("rendered frames per camera per simulated second", default=10.0)
    joint_state_rate_hz: float = doc("node: JointState publish rate (sim time)", default=50.0)
    wrench_rate_hz: float = doc("node: WrenchStamped publish rate per arm (sim time)", default=100.0)
    part_pose_rate_hz: float = doc("node: part pose PoseArray publish rate (sim time)", default=10.0)
    clock_rate_hz: float = doc("node: /clock publish rate (sim time)", default=100.0)
    gt_mask_every: int = doc("node: render the ground-truth body-id mask with every n-th frame (0: never); "
                             "frames without it skip the segmentation pass (EGL: ~2x faster)", default=1)
    view_rate_hz: float = doc("node: wall-clock floor of each camera's viewer stream (/cell/<camera>/view/compressed) "
                              "while it has subscribers: a camera whose own frames come slower (a low camera_rate_hz, "
                              "a slow cell, cameras off) gets extra view-only renders at view_width; 0: the camera's "
                              "own frames only", default=2.0)
    view_max_rate_hz: float = doc("node: most viewer-stream frames per second and camera (wall clock): a camera "
                                  "frame gets its viewer JPEG only when one is due, so a fast cell does not encode "
                                  "every frame for a page that shows a few", default=2.5)
    view_width: int = doc("node: width of the viewer stream's JPEG frames px (height to scale)", default=320)
    view_jpeg_quality: int = doc("node: JPEG quality of the viewer stream (1-100)", default=80)
    render_workers: bool = doc("node: render each camera in its own process mirroring the scene", default=True)
    renderer: str = doc("'tiny' (TinyRenderer) or 'egl' (EGL plugin, software without a GPU)", default="egl")
    robot_visual: str = doc("'light' renders the arms with their collision meshes (4x faster), 'full' with the visual meshes", default="light")
    shadows: bool = doc("render shadows (about 2x slower)", default=False)
    camera_near: float = doc("near clipping plane", default=0.02)
    camera_far: float = doc("far clipping plane", default=4.0)
    hand_eye_width: int = doc("hand-eye image width px", default=640)
    hand_eye_height: int = doc("hand-eye image height px", default=480)
    hand_eye_fx: float = doc("hand-eye focal length x px (RealSense D435 colour ~615)", default=615.0)
    hand_eye_fy: float = doc("hand-eye focal length y px", default=615.0)
    hand_eye_cx: float = doc("hand-eye principal point x px", default=320.0)
    hand_eye_cy: float = doc("hand-eye principal point y px", default=240.0)
    hand_eye_offset: list[float] = doc("hand-eye optical centre in the panda_hand frame (x, y, z); it looks along hand z",
                                       default_factory=lambda: [0.065, 0.0, 0.02])
    overhead_width: int = doc("overhead image width px", default=640)
    overhead_height: int = doc("overhead image height px", default=480)
    overhead_fx: float = doc("overhead focal length x px", default=554.0)
    overhead_fy: float = doc("overhead focal length y px", default=554.0)
    overhead_cx: float = doc("overhead principal point x px", default=320.0)
    overhead_cy: float = doc("overhead principal point y px", default=240.0)
    overhead_eye: list[float] = doc("overhead camera position (world)", default_factory=lambda: [0.5, 0.0, 1.3])
    overhead_target: list[float] = doc("point the overhead camera looks at (world)", default_factory=lambda: [0.5, 0.0, 0.0])
    arm_spacing: float = doc("distance between the two arm bases (on the shared base, along world y)", default=0.6)
    arm_max_force: float = doc("joint motor force limit N*m (Panda: 87)", default=87.0)
    arm_max_speed: float = doc("joint speed used for scripted moves rad/s", default=1.0)
    arm_home: list[float] = doc("home joint positions of each arm (7)",
                                default_factory=lambda: [0.0, -0.5, 0.0, -2.2, 0.0, 1.7, 0.785])
    gripper_force: float = doc("finger motor force N", default=40.0)
    grasp_model: str = doc("'constraint': a closed hand holding a part between both fingers fixes it to the hand "
                           "(a simulator shortcut, labelled grasp_constraint in the record); 'friction': the fingers "
                           "squeeze it under gripper_force and only contact friction holds it", default="constraint")
    finger_friction: float = doc("lateral friction of the finger pads (rubber-tipped Franka fingers)", default=1.2)
    gripper_speed: float = doc("'friction': finger closing/opening speed m/s (libfranka's grasp speed; the URDF's limit "
                               "is 0.2): closed under velocity control limited by gripper_force, so a finger cannot "
                               "cross a thin part in one physics step", default=0.1)
    finger_mass: float = doc("'friction': mass of each finger kg, its inertia set to mass x 1e-4 m^2 (pybullet_data's "
                             "URDF: 0.1 kg with 0.1 kg*m^2; franka_description's 15 g let bench insert's 20 g peg "
                             "squeeze through a 0.2 mm interference fit)", default=0.1)
    finger_contact_stiffness: float = doc("'friction': finger pad contact stiffness N/m (pybullet_data's URDF: 3e4, "
                                          "a 1.3 mm squash under 40 N, half a 4 mm pin's radius)", default=1.0e6)
    finger_contact_damping: float = doc("'friction': finger pad contact damping N*s/m", default=1.0e3)
    finger_spinning_friction: float = doc("spinning friction of the finger pads, m (resists a part turning "
                                          "about the squeeze axis)", default=0.01)
    stage_xy: list[float] = doc("rotating stage centre on the table (x, y)", default_factory=lambda: [0.55, -0.3])
    stage_radius: float = doc("turntable radius", default=0.1)
    stage_height: float = doc("turntable top height above the table", default=0.06)
    stage_max_speed: float = doc("turntable speed limit rad/s", default=1.0)
    jig_xy: list[float] = doc("soft jig centre on the table (x, y)", default_factory=lambda: [0.55, 0.0])
    jig_radius: float = doc("soft jig membrane radius (dissertation: 160 mm diameter)", default=0.08)
    jig_height: float = doc("soft jig bed top height above the table", default=0.06)
    jig_fixed: bool = doc("the jig is bolted to the table (false: it slides, as on the force plate of Fig 4.7)",
                          default=True)
    jig_mass: float = doc("whole jig mass incl. 450 g of glass beads (used when jig_fixed is false)", default=1.2)
    jig_table_friction: float = doc("friction between the jig base and the table", default=0.5)
    jig_bed_stiffness: float = doc("vented bed contact stiffness N/m per contact point (compliant)", default=250.0)
    jig_bed_damping: float = doc("vented bed contact damping N*s/m", default=5.0)
    jig_friction: float = doc("membrane friction coefficient (silicone, high)", default=1.0)
    jig_vacuum_pressure: float = doc("confining pressure when evacuated Pa (dissertation: about 90 kPa)", default=90000.0)
    jig_hold_efficiency: float = doc("fraction of the confining pressure that acts as holding stress on the footprint", default=0.2)
    jig_conform_depth: float = doc("depth the membrane wraps up the part's sides when pressed in", default=0.006)
    jig_filter_steps: int = doc("physics steps the external load is averaged over before a break-out is decided", default=12)
    tray_xy: list[float] = doc("part tray centre on the table (x, y)", default_factory=lambda: [0.4, 0.4])
    tray_rows: int = doc("tray slot rows", default=2)
    tray_cols: int = doc("tray slot columns", default=3)
    tray_pitch: float = doc("tray slot spacing", default=0.09)
    part_density: float = doc("density used when a part has no mass kg/m^3", default=1200.0)
    part_friction: float = doc("part lateral friction", default=0.8)
    part_collision: str = doc("dynamic parts collide through 'hull' (one convex hull: fills every bore) or "
                              "'pieces' (convex prisms that keep holes open, sim.collision; computed once per "
                              "mesh and cached)", default="hull")
    part_collision_tol: float = doc("'pieces': how far a piece may reach outside its part, m (0.05 mm keeps a "
                                    "0.1 mm clearance open)", default=5e-5)
    part_collision_margin: float = doc("'pieces': Bullet's collision margin of a part, m (its default 1 mm "
                                       "would close every clearance below it)", default=0.0)
    collision_cache: str = doc("folder of cached collision pieces ('' : ~/.cache/arcell/collision)", default="")
    seed: int = doc("random seed", default=0)
    state_file: str = doc("node: keep the scene in this JSON file (sim/state.py; '': not kept) and restore it "
                          "at start: the supervisor names one in its run folder", default="")
    state_rate_hz: float = doc("node: how often the parts' poses and the joints are saved to state_file (wall "
                               "clock; a change of the scene's structure is saved at once)", default=5.0)

    def __post_init__(self) -> None:
        if self.physics_hz < 30 or self.physics_hz > 2000:
            raise ValueError(f"physics_hz must be in [30, 2000], got {self.physics_hz}")
        if not 1 <= self.solver_iterations <= 10000:
            raise ValueError(f"solver_iterations must be in [1, 10000], got {self.solver_iterations}")
        for name in ("camera_rate_hz", "joint_state_rate_hz", "wrench_rate_hz", "part_pose_rate_hz", "clock_rate_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= self.physics_hz):
                raise ValueError(f"{name} must be in [0, physics_hz], got {v}")
        if not (math.isfinite(self.view_rate_hz) and 0.0 <= self.view_rate_hz <= 30.0):
            raise ValueError(f"view_rate_hz must be in [0, 30] Hz, got {self.view_rate_hz}")
        if not (math.isfinite(self.view_max_rate_hz) and 0.0 < self.view_max_rate_hz <= 60.0
                and self.view_max_rate_hz >= self.view_rate_hz):
            raise ValueError(f"view_max_rate_hz must be in (0, 60] Hz and >= view_rate_hz, got {self.view_max_rate_hz}")
        if not (16 <= self.view_width <= 4096 and 1 <= self.view_jpeg_quality <= 100):
            raise ValueError("view_width must be in [16, 4096] px and view_jpeg_quality in [1, 100]")
        if self.renderer not in RENDERERS:
            raise ValueError(f"renderer must be one of {RENDERERS}, got {self.renderer!r}")
        if self.robot_visual not in ROBOT_VISUALS:
            raise ValueError(f"robot_visual must be one of {ROBOT_VISUALS}, got {self.robot_visual!r}")
        for cam in ("hand_eye", "overhead"):
            w, h = getattr(self, f"{cam}_width"), getattr(self, f"{cam}_height")
            if not (8 <= w <= 4096 and 8 <= h <= 4096):
                raise ValueError(f"{cam} image size must be in [8, 4096], got {w}x{h}")
            for k in ("fx", "fy"):
                if not getattr(self, f"{cam}_{k}") > 0:
                    raise ValueError(f"{cam}_{k} must be > 0")
        if not 0 < self.camera_near < self.camera_far:
            raise ValueError("need 0 < camera_near < camera_far")
        _vec("hand_eye_offset", self.hand_eye_offset, 3)
        _vec("overhead_eye", self.overhead_eye, 3)
        _vec("overhead_target", self.overhead_target, 3)
        _vec("arm_home", self.arm_home, 7)
        for name in ("stage_xy", "jig_xy", "tray_xy"):
            _vec(name, getattr(self, name), 2)
        for name in ("arm_spacing", "arm_max_force", "arm_max_speed", "gripper_force", "stage_radius",
                     "stage_height", "stage_max_speed", "jig_radius", "jig_height", "jig_bed_stiffness", "jig_table_friction",
                     "jig_bed_damping", "jig_friction", "tray_pitch", "part_density", "part_friction"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if not 0 <= self.jig_hold_efficiency <= 1:
            raise ValueError(f"jig_hold_efficiency must be in [0, 1], got {self.jig_hold_efficiency}")
        if not (self.jig_vacuum_pressure >= 0 and self.jig_conform_depth >= 0):
            raise ValueError("jig_vacuum_pressure and jig_conform_depth must be >= 0")
        if not (self.jig_mass > 0.5 and self.jig_height > 0.025):
            raise ValueError("jig_mass must be > 0.5 kg (beads 0.45 kg) and jig_height > 25 mm")
        if self.grasp_model not in ("constraint", "friction"):
            raise ValueError(f"grasp_model must be 'constraint' or 'friction', got {self.grasp_model!r}")
        for name in ("gripper_speed", "finger_mass", "finger_contact_stiffness", "finger_contact_damping"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if not (math.isfinite(self.finger_friction) and self.finger_friction > 0 and self.finger_spinning_friction >= 0):
            raise ValueError("finger_friction must be > 0 and finger_spinning_friction >= 0")
        if self.part_collision not in ("hull", "pieces"):
            raise ValueError(f"part_collision must be 'hull' or 'pieces', got {self.part_collision!r}")
        if not (self.part_collision_tol > 0 and self.part_collision_margin >= 0):
            raise ValueError("part_collision_tol must be > 0 and part_collision_margin >= 0")
        if self.gt_mask_every < 0:
            raise ValueError(f"gt_mask_every must be >= 0, got {self.gt_mask_every}")
        if not (math.isfinite(self.state_rate_hz) and 0.1 <= self.state_rate_hz <= 100.0):
            raise ValueError(f"state_rate_hz must be in [0.1, 100] Hz, got {self.state_rate_hz}")
        if self.jig_filter_steps < 1 or self.tray_rows < 1 or self.tray_cols < 1:
            raise ValueError("jig_filter_steps, tray_rows, tray_cols must be >= 1")

    @property
    def dt(self) -> float:
        return 1.0 / self.physics_hz
