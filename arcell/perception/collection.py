"""Automatic multi-view collection on the rotating stage (dissertation §2.4.1, Fig 2.3, Fig 2.26).

The hand-eye camera on the right arm moves through viewpoint patterns (elevations around the
stage) while the rotating stage turns the object on its marker pedestal; the collection scene
has a chroma-key backdrop (a floor sheet, a cover over the stage and a back wall; violet, since
one of the six objects is green). Every frame goes through the marker annotator (multi-marker
PnP, pedestal masked with the empty scene of that viewpoint).

Two plans:

- ``sweep``: the dissertation's fixed sweep, every viewpoint x ``orientations`` stage angles;
- ``closed``: the collector picks the next (viewpoint, stage angle) itself. Coverage bins are
  (viewpoint pattern, object azimuth seen from the camera in ``azimuth_bins`` sectors), filled
  from the annotator's measured pose, a frame counting only when its viewpoint is new (appendix
  A.2). Each sector gets ``per_bin`` evenly spaced slots (so the frames filling them are novel);
  the next frame fills the open slot nearest the stage angle in the current viewpoint (arm moves
  are the expensive ones); a viewpoint whose bins are full is left for the least-covered one. It
  stops when every bin holds ``per_bin``.

Rendering runs in ``workers`` processes mirroring the physics cell (sim.render_worker), so two
cores render while this process steps physics and annotates; the closed loop plans up to one
frame per worker ahead, counting frames in flight as pending in their predicted bins.

ROS-free: ``Collector.run(on_frame)`` calls ``on_frame(CollectedFrame)`` for each annotated frame;
``arcell collect`` publishes them for the recorder node, ``collect_dataset`` writes COCO.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from arcell.frames import translation
from arcell.perception.annotator import AnnotationResult, Annotator
from arcell.perception.coverage import ViewpointFilter
from arcell.perception.objects import ObjectDB

log = logging.getLogger(__name__)

CHROMA_RGBA = (0.45, 0.10, 0.90, 1.0)  # violet: far in hue from every database object
PLANS = ("closed", "sweep")


@dataclass(frozen=True)
class CollectionParams:
    """What shapes a collection session. Angles in degrees, lengths in metres."""

    elevations_deg: tuple[float, ...] = (15.0, 30.0, 45.0, 60.0, 75.0)  # the 5 viewpoint patterns
    distance: float = 0.38  # camera to the object's centre
    view_azimuth_deg: float = 90.0  # where the camera stands around the stage (90: between the arms)
    orientations: int = 120  # stage angles per viewpoint of the fixed sweep (the dissertation: 120)
    azimuth_bins: int = 8  # coverage sectors of the object azimuth seen from the camera
    per_bin: int = 3  # kept frames wanted per (viewpoint, azimuth sector)
    plan: str = "closed"
    stage_tol_deg: float = 0.5
    stage_timeout_s: float = 4.0  # sim seconds the stage may take to reach an angle
    max_misses: int = 24  # consecutive frames without the object's annotation: give up on it
    workers: int = 2  # render processes (0: render here)
    renderer: str = "egl"
    min_translation_mm: float = 25.0  # appendix A.2
    min_rotation_deg: float = 10.0  # A.2 uses 30°; the camera always faces the object here, so views
    # differ by rotation only and 30° would allow 1.5 frames per 45° sector

    def __post_init__(self):
        if not self.elevations_deg or any(not 0 < e < 90 for e in self.elevations_deg):
            raise ValueError("elevations must be in (0, 90) degrees")
        if self.orientations < 1 or self.azimuth_bins < 1 or self.per_bin < 1:
            raise ValueError("orientations, azimuth_bins and per_bin must be >= 1")
        if self.plan not in PLANS:
            raise ValueError(f"plan must be one of {PLANS}, got {self.plan!r}")
        if not 0.15 <= self.distance <= 0.9:
            raise ValueError("distance must be in [0.15, 0.9] m")
        if self.workers < 0 or self.max_misses < 1:
            raise ValueError("workers must be >= 0 and max_misses >= 1")


@dataclass
class CollectedFrame:
    """One annotated frame of the collection."""

    index: int
    label: str
    viewpoint: int
    stage_deg: float  # the stage angle actually reached
    stamp_ns: int  # sim time of the snapshot
    rgb: np.ndarray
    camera_pose: np.ndarray  # (4, 4) world_T_optical
    intrinsics: tuple  # (w, h, fx, fy, cx, cy)
    result: AnnotationResult
    kept: bool  # novel viewpoint that filled a bin
    bin: tuple[int, int] | None
    joint_state: object = None  # sim.cell.JointStateSample
    board_distance: float | None = None  # camera to pedestal centre, m (Eq 2.6's d_s)
    background: np.ndarray | None = None


@dataclass
class ObjectReport:
    label: str
    frames: int = 0
    annotated: int = 0
    kept: int = 0
    frames_to_full: int | None = None  # frames rendered until every bin was full
    coverage: float = 0.0
    stopped: str = ""
    counts: Counter = field(default_factory=Counter)
    histogram: list = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"label": self.label, "frames": self.frames, "annotated": self.annotated, "kept": self.kept,
                "frames_to_full_coverage": self.frames_to_full, "coverage": round(self.coverage, 4),
                "stopped": self.stopped, "counts": dict(self.counts), "histogram": self.histogram}


class ViewCoverage:
    """(viewpoint, azimuth sector) histogram of one object's kept frames."""

    def __init__(self, n_views: int, n_bins: int, per_bin: int, flt: ViewpointFilter):
        self.counts = np.zeros((n_views, n_bins), int)
        self.pending = np.zeros((n_views, n_bins), int)
        self.slot_filled = np.zeros((n_views, n_bins, per_bin), bool)  # the closed loop's plan
        self.slot_pending = np.zeros((n_views, n_bins, per_bin), bool)
        self.slot_dead = np.zeros((n_views, n_bins, per_bin), bool)
        self.per_bin = per_bin
        self.filter = flt

    def full(self) -> bool:
        return bool(np.all(self.counts >= self.per_bin))

    def progress(self) -> float:
        return float(np.mean(np.minimum(self.counts, self.per_bin)) / self.per_bin)


def relative_azimuth_deg(view_azimuth_deg: float, object_yaw_deg: float) -> float:
    """Azimuth of the camera seen from the object's frame (0..360): what the image shows of it."""
    return (view_azimuth_deg - object_yaw_deg) % 360.0


def measured_view(T_co: np.ndarray, centre_z: float = 0.0) -> tuple[float, float]:
    """(elevation, azimuth) in degrees of the camera seen from the point (0, 0, centre_z) of the
    object frame (the point the camera looks at), from the annotated pose."""
    T = np.asarray(T_co, float)
    c = -T[:3, :3].T @ T[:3, 3] - np.array([0.0, 0.0, centre_z])  # camera centre in the object frame
    return math.degrees(math.atan2(c[2], math.hypot(c[0], c[1]))), math.degrees(math.atan2(c[1], c[0])) % 360.0


def _chroma_parts(stage_xy, stage_top: float, stage_radius: float, view_azimuth_deg: float) -> list[dict]:
    """Backdrop bodies: a floor sheet around the stage, a closed cover over it (the turntable sits
    inside without touching it, so it turns freely) and a wall behind it, seen from the camera side."""
    import trimesh

    a = math.radians(view_azimuth_deg)
    u = np.array([math.cos(a), math.sin(a)])  # from the stage towards the camera
    Rz = trimesh.transformations.rotation_matrix(a, (0, 0, 1))
    s = np.asarray(stage_xy, float)

    def placed(mesh, centre_xy, z):
        mesh.apply_transform(Rz)
        mesh.apply_translation((centre_xy[0], centre_xy[1], z))
        return mesh

    floor = placed(trimesh.creation.box((0.55, 0.9, 0.003)), s - 0.075 * u, 0.0015)
    cover = trimesh.creation.cylinder(radius=stage_radius + 0.006, height=stage_top + 0.003, sections=64)
    cover.apply_translation((s[0], s[1], (stage_top + 0.003) / 2))
    wall = placed(trimesh.creation.box((0.004, 1.0, 0.8)), s - 0.36 * u, 0.4)
    return [{"id": "chroma_floor", "mesh": floor}, {"id": "chroma_cover", "mesh": cover},
            {"id": "chroma_wall", "mesh": wall}]


class Collector:
    """A collection session on one simulated cell. ``close()`` ends the render workers.

    db : object database; hidden_markers : labels spawned without marker cells (fault injection:
        an object whose markers are never visible)
    cell_params : sim.params.CellParams for the collection scene (e.g. a slow stage)
    """

    def __init__(self, db: ObjectDB, params: CollectionParams | None = None, cell_params=None,
                 hidden_markers: tuple[str, ...] = ()):
        import dataclasses

        from sim.cell import Cell
        from sim.names import HAND_EYE_ARM
        from sim.params import CellParams

        self.db = db
        self.p = params or CollectionParams()
        cp = cell_params or CellParams(renderer=self.p.renderer, real_time=False)
        self.cell_params = dataclasses.replace(cp, renderer=self.p.renderer)
        self.cell = Cell(self.cell_params)
        self.arm = HAND_EYE_ARM
        self.hidden = set(hidden_markers)
        c = self.cell
        self.T_hand_ee = np.linalg.inv(c.hand_pose(self.arm)) @ c.ee_pose(self.arm)
        self.stage_top = float(c.stage_top_pose()[2, 3])
        P = self.cell_params
        self.cover_top = P.stage_height + 0.003  # the chroma cover rises 3 mm above the turntable
        for part in _chroma_parts(P.stage_xy, P.stage_height, P.stage_radius, self.p.view_azimuth_deg):
            c.spawn_part(part["id"], part["mesh"], np.eye(4), fixed=True, rgba=list(CHROMA_RGBA))
        self.intrinsics = c.intrinsics("hand_eye")
        w, h, fx, fy, cx, cy = self.intrinsics
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        self.annotator = Annotator(db, intrinsics=K)
        self.counts: Counter = Counter()
        self.workers = []
        if self.p.workers:
            from sim.render_worker import RenderWorker

            self.workers = [RenderWorker(self.cell_params, ["hand_eye"], threads=1, wait=False)
                            for _ in range(self.p.workers)]
            for wk in self.workers:
                wk.wait_ready(120.0)
        self._specs_version = 0
        self._view = None
        self._backgrounds: dict[int, np.ndarray] = {}
        self._bg_target: tuple | None = None  # the camera target the backgrounds were rendered for

    # ------------------------------------------------------------------ motion
    def camera_target(self, obj) -> np.ndarray:
        sx, sy = self.cell_params.stage_xy
        return np.array([sx, sy, self.cover_top + obj.pedestal.thickness + 0.5 * obj.height])

    def viewpoint_pose(self, v: int, obj) -> np.ndarray:
        """(4, 4) world_T_optical wanted for viewpoint pattern v looking at ``obj`` on the stage."""
        from sim.pedestal import orbit_camera

        return orbit_camera(self.camera_target(obj), self.p.distance, self.p.elevations_deg[v],
                            self.p.view_azimuth_deg)

    def move_to_view(self, v: int, obj) -> float:
        """Move the hand-eye arm to viewpoint v; the camera position error in metres."""
        T_cam = self.viewpoint_pose(v, obj)
        T_hand = T_cam @ np.linalg.inv(translation(self.cell_params.hand_eye_offset))
        self.cell.move_arm_to(self.arm, T_hand @ self.T_hand_ee, tol=0.004)
        err = float(np.linalg.norm(self.cell.camera_pose("hand_eye")[:3, 3] - T_cam[:3, 3]))
        if err > 0.01:  # IK took a bad branch from the last posture: again from the home posture
            self.counts["arm_retries_from_home"] += 1
            self.cell.set_arm_positions(self.arm, self.cell_params.arm_home)
            self.cell.step(24)
            self.cell.move_arm_to(self.arm, T_hand @ self.T_hand_ee, tol=0.004)
            err = float(np.linalg.norm(self.cell.camera_pose("hand_eye")[:3, 3] - T_cam[:3, 3]))
        if err > 0.02:
            self.counts["viewpoint_off_by_2cm"] += 1
        self._view = v
        return err

    def turn_stage(self, deg: float) -> bool:
        """Command the stage and step until it is within tolerance; False when it does not get there."""
        c = self.cell
        cur = c.stage_angle()
        target = cur + math.radians((deg - math.degrees(cur) + 180.0) % 360.0 - 180.0)  # the short way
        c.set_stage_angle(target)
        tol = math.radians(self.p.stage_tol_deg)
        steps = int(self.p.stage_timeout_s * self.cell_params.physics_hz)
        for i in range(steps):
            if abs(c.stage_angle() - target) < tol and i > 0:
                return True
            c.step(4)
        return abs(c.stage_angle() - target) < tol

    def _follow_stage(self, label: str, rel: dict) -> None:
        T_top = self.cell.stage_top_pose()
        for pid, T_rel in rel.items():
            self.cell.set_part_pose(pid, T_top @ T_rel)

    # ------------------------------------------------------------------ scene
    def _spawn(self, obj) -> dict:
        from sim.pedestal import MARKERS_SUFFIX, spawn_in_cell

        T_top = self.cell.stage_top_pose()
        sx, sy = self.cell_params.stage_xy
        T = np.eye(4)
        T[:2, :2] = T_top[:2, :2]
        T[:3, 3] = [sx, sy, self.cover_top + obj.pedestal.thickness]
        spawn_in_cell(self.cell, obj, T, self.db.dictionary)
        ids = [obj.label, f"{obj.label}__pedestal", f"{obj.label}{MARKERS_SUFFIX}"]
        if obj.label in self.hidden:
            self.cell.remove_part(f"{obj.label}{MARKERS_SUFFIX}")
            ids.pop()
        self._specs_version += 1
        return {pid: np.linalg.inv(T_top) @ self.cell.part_pose(pid) for pid in ids}

    def _remove(self, obj) -> None:
        from sim.pedestal import remove_from_cell

        remove_from_cell(self.cell, obj.label)
        self._specs_version += 1

    def backgrounds(self, obj) -> None:
        """Render the empty scene from every viewpoint (the annotator's mask fill, and BS's source)."""
        for v in range(len(self.p.elevations_deg)):
            self.move_to_view(v, obj)
            rgb, _, _ = self.cell.render("hand_eye", mask=False)
            self._backgrounds[v] = rgb

    def chart_colours(self) -> np.ndarray:
        """(24, 3) colours (0-255) of the colour chart laid on the stage, seen from the middle viewpoint
        (the source side of BS+CC's colour correction)."""
        from arcell.perception.workscene import _tile_mesh, chart_tiles, measure_chart
        from sim.pedestal import orbit_camera

        sx, sy = self.cell_params.stage_xy
        centre = (sx, sy, self.cover_top + 0.001)
        tiles = chart_tiles(centre)
        ids = []
        for k, (c, rgb) in enumerate(tiles):
            T = np.eye(4)
            T[:3, 3] = c
            ids.append(f"chart_{k}")
            self.cell.spawn_part(ids[-1], _tile_mesh(), T, fixed=True, rgba=[*rgb, 1.0])
        T_cam = orbit_camera(centre, self.p.distance, 60.0, self.p.view_azimuth_deg)

        T_hand = T_cam @ np.linalg.inv(translation(self.cell_params.hand_eye_offset))
        self.cell.move_arm_to(self.arm, T_hand @ self.T_hand_ee, tol=0.004)
        self._view = None
        rgb, _, _ = self.cell.render("hand_eye", mask=False)
        w, h, fx, fy, cx, cy = self.intrinsics
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        out = measure_chart(rgb, K, self.cell.camera_pose("hand_eye"), tiles)
        for pid in ids:
            self.cell.remove_part(pid)
        return out

    # ------------------------------------------------------------------ rendering
    def _render_async(self, jobs: list, job: dict) -> None:
        """Snapshot the cell for ``job``; render in a free worker (or here)."""
        c = self.cell
        job["stamp_ns"] = int(round(c.time_s * 1e9))
        job["camera_pose"] = c.camera_pose("hand_eye")
        job["joint_state"] = c.joint_state()
        job["stage_deg"] = math.degrees(c.stage_angle())
        if not self.workers:
            job["rgb"] = c.render("hand_eye", mask=False)[0]
            jobs.append(job)
            return
        wk = next(w for w in self.workers if not w.busy)
        wk.submit(c.time_s, c.kinematic_state(), c.part_specs(), self._specs_version, mask=False)
        job["worker"] = wk
        jobs.append(job)

    def _free_worker(self) -> bool:
        return not self.workers or any(not w.busy for w in self.workers)

    def _collect_done(self, jobs: list, block: bool) -> list[dict]:
        done = []
        if not self.workers:
            done, jobs[:] = list(jobs), []
            return done
        deadline = time.monotonic() + (30.0 if block else 0.0)
        while True:
            for job in list(jobs):
                try:
                    frames = job["worker"].poll(0.0)
                except RuntimeError as exc:
                    self.counts["render_errors"] += 1
                    log.warning("render worker: %s", exc)
                    jobs.remove(job)
                    job["rgb"] = None
                    done.append(job)
                    continue
                if frames is not None:
                    job["rgb"] = frames[0].rgb
                    jobs.remove(job)
                    done.append(job)
            if done or not block or not jobs:
                return done
            if time.monotonic() > deadline:
                raise RuntimeError("render workers stopped answering")
            if not all(w.alive() for w in self.workers):
                raise RuntimeError("a render worker died")
            time.sleep(0.002)

    # ------------------------------------------------------------------ planning
    def _angles(self) -> np.ndarray:
        return np.arange(self.p.orientations) * 360.0 / self.p.orientations

    def _predicted_bin(self, angle_deg: float) -> int:
        return self._az_bin(relative_azimuth_deg(self.p.view_azimuth_deg, angle_deg))

    def _az_bin(self, az_deg: float) -> int:
        """Sectors centred on 0, 360/n, ... (as the annotator's azimuth bins)."""
        w = 360.0 / self.p.azimuth_bins
        return int(math.floor(((az_deg % 360.0) + w / 2) / w)) % self.p.azimuth_bins

    def _slot_rel(self, b: int, j: int) -> float:
        """Relative azimuth of slot j of sector b: per_bin slots evenly spaced over the circle, so
        frames filling them are 360 / (bins x per_bin) degrees apart (novel under appendix A.2)."""
        sep = 360.0 / (self.p.azimuth_bins * self.p.per_bin)
        return (self._bin_centre(b) + (j - (self.p.per_bin - 1) / 2.0) * sep) % 360.0

    def _next_closed(self, cov: ViewCoverage, tried: np.ndarray, cur_angle: float):
        """(viewpoint, angle index, slot) for the next frame, or None when nothing is left to try.

        The current viewpoint while it has open sectors (arm moves are the expensive ones), else the
        least-covered one; in it the open slot (of a sector short of per_bin) nearest to the stage's
        angle, at the untried stage angle nearest to that slot.
        """
        angles = self._angles()
        sep = 360.0 / (self.p.azimuth_bins * self.p.per_bin)
        have = cov.counts + cov.pending
        nv = len(self.p.elevations_deg)
        open_slots = ~cov.slot_filled & ~cov.slot_pending & ~cov.slot_dead
        wanted = (have < cov.per_bin)[:, :, None] & open_slots
        views = [v for v in range(nv) if wanted[v].any()]
        if not views:
            return None
        v = self._view if self._view in views else min(views, key=lambda u: (int(np.minimum(have[u], cov.per_bin).sum()), u))
        cur_rel = self._rel(cur_angle)
        cands = [(_ang_dist(self._slot_rel(b, j), cur_rel), b, j)
                 for b in range(self.p.azimuth_bins) for j in range(self.p.per_bin) if wanted[v, b, j]]
        for _, b, j in sorted(cands):
            target = (self.p.view_azimuth_deg - self._slot_rel(b, j)) % 360.0  # the stage angle
            d = _ang_dist(angles, target)
            d[tried[v]] = np.inf
            i = int(np.argmin(d))
            if d[i] <= sep / 2:
                return v, i, (b, j)
            cov.slot_dead[v, b, j] = True  # no untried angle near it: give the slot up
        return self._next_closed(cov, tried, cur_angle) if wanted.any() else None

    def _fill_slot(self, cov: ViewCoverage, job: dict, measured: tuple[int, int]) -> None:
        """A kept frame fills its planned slot, or (measured elsewhere) the nearest open slot there."""
        if job["slot"] is not None and measured == (job["v"], job["slot"][0]):
            cov.slot_filled[job["v"], job["slot"][0], job["slot"][1]] = True
            return
        mv, mb = measured
        free = [j for j in range(self.p.per_bin) if not cov.slot_filled[mv, mb, j]]
        if free:
            rel = self._rel(job["stage_deg"])
            j = min(free, key=lambda k: _ang_dist(self._slot_rel(mb, k), rel))
            cov.slot_filled[mv, mb, j] = True

    def _bin_centre(self, b: int) -> float:
        return b * 360.0 / self.p.azimuth_bins

    def _rel(self, angle: float) -> float:
        return relative_azimuth_deg(self.p.view_azimuth_deg, angle)

    # ------------------------------------------------------------------ session
    def collect_object(self, label: str, on_frame=None, start_index: int = 0, max_frames: int | None = None
                       ) -> ObjectReport:
        """Collect one object; ``on_frame(CollectedFrame)`` for every rendered frame."""
        obj = self.db.get(label)
        rep = ObjectReport(label)
        nv, na = len(self.p.elevations_deg), self.p.orientations
        cov = ViewCoverage(nv, self.p.azimuth_bins, self.p.per_bin,
                           ViewpointFilter(self.p.min_translation_mm, self.p.min_rotation_deg))
        target = tuple(np.round(self.camera_target(obj), 5))
        if target != self._bg_target:  # the viewpoints look at the object's centre: per height
            self.backgrounds(obj)
            self._bg_target = target
        self.cell.set_stage_angle(0.0)
        self.turn_stage(0.0)
        rel = self._spawn(obj)
        tried = np.zeros((nv, na), bool)
        sweep = iter([(v, i) for v in range(nv) for i in range(na)])
        jobs: list[dict] = []
        misses = 0
        index = start_index
        limit = max_frames if max_frames is not None else nv * na
        try:
            while True:
                stop = rep.stopped
                while not stop and self._free_worker() and rep.frames + len(jobs) < limit:
                    slot = None
                    if self.p.plan == "sweep":
                        nxt = next(sweep, None)
                    else:
                        nxt = self._next_closed(cov, tried, math.degrees(self.cell.stage_angle()))
                        if nxt is not None:
                            v, i, slot = nxt
                            nxt = (v, i)
                    if nxt is None:
                        break
                    v, i = nxt
                    tried[v, i] = True
                    if self._view != v:
                        self.move_to_view(v, obj)
                    angle = float(self._angles()[i])
                    if not self.turn_stage(angle):
                        rep.counts["stage_not_reached"] += 1
                        self.counts["stage_not_reached"] += 1
                        continue
                    self._follow_stage(label, rel)
                    b = self._predicted_bin(angle)
                    cov.pending[v, b] += 1
                    if slot is not None:
                        cov.slot_pending[v, slot[0], slot[1]] = True
                    self._render_async(jobs, {"v": v, "i": i, "pred": b, "index": index, "slot": slot})
                    index += 1
                    if not self.workers:
                        break
                if not jobs:
                    if not rep.stopped:
                        rep.stopped = "full coverage" if cov.full() else (
                            "frame limit" if rep.frames >= limit else "no untried viewpoint")
                    break
                for job in self._collect_done(jobs, block=True):
                    cov.pending[job["v"], job["pred"]] -= 1
                    if job["slot"] is not None:
                        cov.slot_pending[job["v"], job["slot"][0], job["slot"][1]] = False
                    rep.frames += 1
                    if job["rgb"] is None:
                        continue
                    frame = self._finish(job, obj, cov, rep)
                    if frame.kept:
                        self._fill_slot(cov, job, frame.bin)
                    misses = 0 if frame.result.by_label().get(label) else misses + 1
                    if rep.frames_to_full is None and cov.full():
                        rep.frames_to_full = rep.frames
                        if self.p.plan == "closed":
                            rep.stopped = "full coverage"
                    if on_frame is not None:
                        on_frame(frame)
                    if misses >= self.p.max_misses and not rep.stopped:
                        rep.stopped = f"markers never seen in {misses} frames"
                        rep.counts["gave_up"] += 1
                        self.counts["objects_without_annotations"] += 1
        finally:
            for job in jobs:  # an exception mid-flight: drain the workers
                try:
                    self._collect_done([job], block=True)
                except RuntimeError:
                    pass
            self._remove(obj)
        rep.coverage = cov.progress()
        rep.histogram = cov.counts.tolist()
        return rep

    def _finish(self, job: dict, obj, cov: ViewCoverage, rep: ObjectReport) -> CollectedFrame:
        v = job["v"]
        bg = self._backgrounds.get(v)
        result = self.annotator.annotate(job["rgb"], camera_in_table=job["camera_pose"], background=bg)
        ann = result.by_label().get(obj.label)
        kept, bin_ = False, None
        if ann is None:
            rep.counts["frames_without_object"] += 1
        else:
            rep.annotated += 1
            el, az = measured_view(ann.pose_camera, 0.5 * obj.height)
            mv = int(np.argmin([abs(el - e) for e in self.p.elevations_deg]))
            mb = self._az_bin(az)
            bin_ = (mv, mb)
            if cov.filter.offer(obj.label, ann.pose_camera):
                kept = True
                rep.kept += 1
                cov.counts[mv, mb] += 1
            else:
                rep.counts["not_novel"] += 1
        T_cp = ann.pose_camera @ obj.pedestal_in_object() if ann is not None else None
        return CollectedFrame(job["index"], obj.label, v, job["stage_deg"], job["stamp_ns"], job["rgb"],
                              job["camera_pose"], self.intrinsics, result, kept, bin_, job["joint_state"],
                              None if T_cp is None else float(np.linalg.norm(T_cp[:3, 3])), bg)

    def run(self, labels, on_frame=None, on_object=None, max_frames: int | None = None) -> list[ObjectReport]:
        """Collect each object in turn; one that fails is reported and the session goes on."""
        reports = []
        index = 0
        for label in labels:
            t0 = time.perf_counter()
            try:
                rep = self.collect_object(label, on_frame, index, max_frames)
            except (ValueError, KeyError) as exc:
                rep = ObjectReport(label, stopped=f"failed: {exc}")
                self.counts["objects_failed"] += 1
            rep.counts["wall_s"] = round(time.perf_counter() - t0, 3)
            index += rep.frames
            reports.append(rep)
            if on_object is not None:
                on_object(rep)
        return reports

    def close(self) -> None:
        if self.workers:
            from sim.render_worker import close_all

            close_all(self.workers)
            self.workers = []
        self.cell.close()

    def __enter__(self) -> Collector:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _ang_dist(a, b):
    d = np.abs((np.asarray(a, float) - np.asarray(b, float) + 180.0) % 360.0 - 180.0)
    return d if d.ndim else float(d)
