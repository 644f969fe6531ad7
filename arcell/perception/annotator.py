"""Automatic annotation with pedestal markers: label, pose, tight box, azimuth, table position, masked image.

Dissertation §2.3.2. Multi-marker method (the proposed one): PnP over the corners of every
visible marker of an object's pedestal (Eq 2.3 / 2.5), a bounding box circumscribing the
projected approximate shape, and the pedestal region (ellipse fit of its projected rim minus the
object's silhouette, steps 1-6) overwritten with a background image. Single-marker method (the
comparison): the pose from one marker only, the box of Eq 2.1 / 2.2 and a uniform-noise mask over
the detected markers.

The core is ROS-free. ``annotate_frame(rgb, intrinsics)`` is the one-call entry point (bags,
datasets); ``Annotator`` keeps the detector, database, background and counters between frames.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from arcell.frames import quat_from_matrix
from arcell.params import doc
from arcell.perception.markers import dictionary
from arcell.perception.objects import ObjectDB, ObjectModel, load_db

log = logging.getLogger(__name__)

METHODS = ("multi", "single")
MASK_MODES = ("background", "fill", "noise", "none")
N_AZIMUTH_BINS = 8
SCHEMA_ID = "arcell.detections/1"


@dataclass(frozen=True)
class AnnotatorParams:
    """Parameters of the annotator node and core."""

    camera: str = doc("camera whose image_raw / camera_info the node subscribes ('hand_eye' or 'overhead')",
                      default="overhead")
    method: str = doc("'multi' (all visible markers, background mask) or 'single' (one marker, noise mask)",
                      default="multi")
    mask_mode: str = doc("how the pedestal region is filled: background | fill (surrounding colour) | noise | none",
                         default="background")
    background_path: str = doc("background image file (PNG) of the empty scene for this camera; '' = none",
                               default="")
    objects_file: str = doc("object database YAML; '' = params/objects.yaml", default="")
    product: str = doc("also annotate the parts of this built-in product ('' = only the database)", default="")
    camera_in_table: list[float] = doc(
        "camera optical frame in the table frame, 16 numbers row-major; all zeros (or empty) = unknown: azimuth"
        " relative to the camera, no table position", default_factory=lambda: [0.0] * 16)
    min_markers: int = doc("markers of an object that must be seen to annotate it", default=1)
    max_reprojection_px: float = doc("reject a pose whose RMS corner reprojection error exceeds this", default=3.0)
    mask_margin_px: float = doc("the pedestal mask grows by this many pixels beyond the fitted rim ellipse",
                                default=3.0)
    object_margin_px: int = doc("the object's silhouette is shrunk by this many pixels before it is kept out of"
                                " the mask", default=3)
    bbox_margin_px: float = doc("single-marker method: the margin m_b of Eq 2.1 / 2.2 in pixels", default=6.0)
    adaptive_window_min: int = doc("ArUco adaptive threshold smallest window (px)", default=7)
    adaptive_window_max: int = doc("ArUco adaptive threshold largest window (px)", default=17)
    adaptive_window_step: int = doc("ArUco adaptive threshold window step (px)", default=10)
    corner_refinement: str = doc("ArUco corner refinement: none | subpix | contour", default="subpix")
    seed: int = doc("seed of the noise mask", default=0)
    publish_masked: bool = doc("publish the masked training image", default=True)

    @property
    def has_camera_in_table(self) -> bool:
        return bool(self.camera_in_table) and any(v != 0.0 for v in self.camera_in_table)

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.mask_mode not in MASK_MODES:
            raise ValueError(f"mask_mode must be one of {MASK_MODES}, got {self.mask_mode!r}")
        if self.camera_in_table and len(self.camera_in_table) != 16:
            raise ValueError("camera_in_table needs 16 numbers (row-major 4x4) or none")
        if self.has_camera_in_table:
            T = np.asarray(self.camera_in_table, float).reshape(4, 4)
            if not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]) or \
                    not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
                raise ValueError("camera_in_table is not a rigid transform")
        if self.min_markers < 1:
            raise ValueError("min_markers must be >= 1")
        if not self.max_reprojection_px > 0:
            raise ValueError("max_reprojection_px must be > 0")
        if self.mask_margin_px < 0 or self.object_margin_px < 0 or self.bbox_margin_px < 0:
            raise ValueError("margins must be >= 0")
        if not (3 <= self.adaptive_window_min <= self.adaptive_window_max and self.adaptive_window_step >= 1):
            raise ValueError("ArUco adaptive windows: need 3 <= min <= max and step >= 1")
        if self.corner_refinement not in _REFINEMENT:
            raise ValueError(f"corner_refinement must be one of {sorted(_REFINEMENT)}")


_REFINEMENT = {"none": cv2.aruco.CORNER_REFINE_NONE, "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
               "contour": cv2.aruco.CORNER_REFINE_CONTOUR}


@dataclass
class ObjectAnnotation:
    """One annotated object in one frame.

    pose_camera : (4, 4) float, object frame in the camera optical frame (M_o^c)
    pose_table : (4, 4) float or None, object frame in the table frame (M_o^b, Eq 2.3)
    bbox : (x0, y0, x1, y1) pixels, clipped to the image
    """

    label: str
    marker_ids: list[int]
    pose_camera: np.ndarray
    pose_table: np.ndarray | None
    bbox: tuple[float, float, float, float]
    azimuth_deg: float
    azimuth_bin: int
    table_position_mm: tuple[float, float] | None
    reprojection_px: float
    method: str
    truncated: bool = False

    def to_dict(self, header: dict | None = None) -> dict:
        """One detection in schema arcell.detections/1 (vision_msgs/Detection2D field names plus extras)."""
        x0, y0, x1, y1 = self.bbox
        T = self.pose_camera
        # x, y, z, w; arcell.frames, not scipy's Rotation: importing scipy.spatial.transform cost the
        # restarted annotator node 1.7 s (load 13) before it could answer anything
        q = quat_from_matrix(T[:3, :3])
        d = {
            "results": [{
                "hypothesis": {"class_id": self.label, "score": 1.0},
                "pose": {"pose": {
                    "position": {"x": float(T[0, 3]), "y": float(T[1, 3]), "z": float(T[2, 3])},
                    "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
                }},
            }],
            "bbox": {"center": {"position": {"x": (x0 + x1) / 2, "y": (y0 + y1) / 2}, "theta": 0.0},
                     "size_x": x1 - x0, "size_y": y1 - y0},
            "id": self.label,
            "pose": _mat_list(T),
            "table_pose": None if self.pose_table is None else _mat_list(self.pose_table),
            "azimuth_deg": float(self.azimuth_deg),
            "azimuth_bin": int(self.azimuth_bin),
            "table_position_mm": None if self.table_position_mm is None else [float(v) for v in
                                                                              self.table_position_mm],
            "marker_ids": [int(v) for v in self.marker_ids],
            "reprojection_px": float(self.reprojection_px),
            "method": self.method,
            "truncated": bool(self.truncated),
        }
        if header is not None:
            d["header"] = header
        return d


@dataclass
class AnnotationResult:
    """Everything one frame gave: the annotations, the masked training image and what was skipped."""

    objects: list[ObjectAnnotation]
    masked: np.ndarray
    mask: np.ndarray
    counts: dict[str, int] = field(default_factory=dict)

    def detections(self, header: dict | None = None) -> list[dict]:
        return [o.to_dict(header) for o in self.objects]

    def payload(self, stamp_ns: int = 0, frame_id: str = "", source: str = "annotator") -> dict:
        """The ``data`` of an arcell.detections/1 envelope (vision_msgs/Detection2DArray field names)."""
        header = make_header(stamp_ns, frame_id)
        return {"header": header, "detections": self.detections(header), "source": source,
                "counts": {k: int(v) for k, v in self.counts.items()}}

    def by_label(self) -> dict[str, ObjectAnnotation]:
        return {o.label: o for o in self.objects}


def make_header(stamp_ns: int, frame_id: str) -> dict:
    return {"stamp": {"sec": int(stamp_ns // 1_000_000_000), "nanosec": int(stamp_ns % 1_000_000_000)},
            "frame_id": str(frame_id)}


def _mat_list(T: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.asarray(T)]


def camera_matrix(intrinsics) -> tuple[np.ndarray, np.ndarray, tuple[int, int] | None]:
    """(K (3, 3), distortion (5,), (width, height) or None) from an Intrinsics-like object or a K matrix."""
    if isinstance(intrinsics, np.ndarray):
        K = np.asarray(intrinsics, float)
        if K.shape != (3, 3):
            raise ValueError(f"K must be (3, 3), got {K.shape}")
        return K, np.zeros(5), None
    try:
        K = np.array([[intrinsics.fx, 0, intrinsics.cx], [0, intrinsics.fy, intrinsics.cy], [0, 0, 1.0]], float)
    except AttributeError:
        K = np.asarray(intrinsics.K, float)
    dist = np.asarray(getattr(intrinsics, "distortion", (0, 0, 0, 0, 0)) or (0, 0, 0, 0, 0), float)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.all(np.isfinite(K)):
        raise ValueError("intrinsics have no valid focal length")
    size = None
    if getattr(intrinsics, "width", None) and getattr(intrinsics, "height", None):
        size = (int(intrinsics.width), int(intrinsics.height))
    return K, dist, size


def azimuth_bin(azimuth_deg: float) -> int:
    """Orientation pattern 0..7: bins of 45° centred on 0°, 45°, ..., 315° (Fig 2.7 axes)."""
    return int(math.floor(((azimuth_deg % 360.0) + 22.5) / 45.0)) % N_AZIMUTH_BINS


class Annotator:
    """Annotate frames of one camera.

    db : the object database (markers -> objects, approximate shapes)
    intrinsics : arcell_msgs_py.images.Intrinsics (or anything with fx, fy, cx, cy, distortion) or K (3, 3)
    camera_in_table : (4, 4) float, the camera optical frame in the table frame (M_c^b); None: azimuth
        relative to the camera and no table position
    background : (h, w, 3) uint8 RGB image of the empty scene (the mask fill for mask_mode 'background')
    """

    def __init__(self, db: ObjectDB | None = None, intrinsics=None, params: AnnotatorParams | None = None,
                 camera_in_table: np.ndarray | None = None, background: np.ndarray | None = None,
                 rng: np.random.Generator | None = None):
        if intrinsics is None:
            raise ValueError("Annotator needs camera intrinsics")
        self.params = params or AnnotatorParams()
        self.db = db if db is not None else load_db(self.params.objects_file or None)
        self.set_intrinsics(intrinsics)
        if camera_in_table is None and self.params.has_camera_in_table:
            camera_in_table = np.asarray(self.params.camera_in_table, float).reshape(4, 4)
        self.camera_in_table = None if camera_in_table is None else _rigid(camera_in_table)
        self.background = None
        if background is not None:
            self.set_background(background)
        elif self.params.background_path:
            self.load_background(self.params.background_path)
        self.rng = rng if rng is not None else np.random.default_rng(self.params.seed)
        self._detector = self._make_detector()
        self._shape_cache: dict[str, list[np.ndarray]] = {}
        self._corner_cache: dict[str, np.ndarray] = {}
        self._rim_cache: dict[tuple[str, int], list[np.ndarray]] = {}
        self.totals: dict[str, int] = {"frames": 0, "frames_without_markers": 0, "unknown_marker_ids": 0,
                                       "objects": 0, "rejected_poses": 0, "bad_frames": 0}

    # --- configuration ---
    def _make_detector(self) -> cv2.aruco.ArucoDetector:
        p = cv2.aruco.DetectorParameters()
        p.adaptiveThreshWinSizeMin = self.params.adaptive_window_min
        p.adaptiveThreshWinSizeMax = self.params.adaptive_window_max
        p.adaptiveThreshWinSizeStep = self.params.adaptive_window_step
        p.cornerRefinementMethod = _REFINEMENT[self.params.corner_refinement]
        p.cornerRefinementWinSize = 3
        p.minMarkerPerimeterRate = 0.02  # markers are small in a 640x480 frame
        return cv2.aruco.ArucoDetector(dictionary(self.db.dictionary), p)

    def set_intrinsics(self, intrinsics) -> None:
        self.K, self.dist, self.size = camera_matrix(intrinsics)
        self._undistorted = not np.any(self.dist)

    def set_background(self, background: np.ndarray) -> None:
        bg = np.asarray(background)
        if bg.ndim != 3 or bg.shape[2] != 3 or bg.dtype != np.uint8:
            raise ValueError(f"background must be (h, w, 3) uint8 RGB, got {bg.shape} {bg.dtype}")
        self.background = np.ascontiguousarray(bg)

    def load_background(self, path: str | Path) -> None:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"cannot read background image {path}")
        self.set_background(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))

    # --- geometry helpers ---
    def project(self, pts: np.ndarray, T_cam_obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (n, 2) of points (n, 3) given in the object frame, and their depths (n,)."""
        pc = pts @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
        z = pc[:, 2]
        if self._undistorted:
            zs = np.maximum(z, 1e-6)
            uv = np.empty((len(pc), 2))
            uv[:, 0] = self.K[0, 0] * pc[:, 0] / zs + self.K[0, 2]
            uv[:, 1] = self.K[1, 1] * pc[:, 1] / zs + self.K[1, 2]
        else:
            uv, _ = cv2.projectPoints(pc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.dist)
            uv = uv.reshape(-1, 2)
        return uv, z

    def _shape_parts(self, obj: ObjectModel) -> list[np.ndarray]:
        parts = self._shape_cache.get(obj.label)
        if parts is None:
            parts = [p.points(32) for p in obj.shape]
            self._shape_cache[obj.label] = parts
        return parts

    # --- the pipeline ---
    def annotate(self, rgb: np.ndarray, camera_in_table: np.ndarray | None = None, method: str | None = None,
                 background: np.ndarray | None = None) -> AnnotationResult:
        """Annotate one RGB frame ((h, w, 3) uint8). Never raises on frame content: skips are counted."""
        method = method or self.params.method
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}")
        self.totals["frames"] += 1
        counts = {"markers": 0, "unknown_marker_ids": 0, "objects": 0, "rejected_poses": 0}
        img = np.asarray(rgb)
        if img.ndim != 3 or img.shape[2] not in (3, 4) or img.dtype != np.uint8:
            self.totals["bad_frames"] += 1
            counts["bad_frames"] = 1
            empty = np.zeros((0, 0, 3), np.uint8) if img.ndim < 2 else np.zeros(img.shape[:2] + (3,), np.uint8)
            return AnnotationResult([], empty, np.zeros(empty.shape[:2], bool), counts)
        if img.shape[2] == 4:
            img = img[:, :, :3]
        T_tc = _rigid(camera_in_table) if camera_in_table is not None else self.camera_in_table
        gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        corners, ids, _ = self._detector.detectMarkers(gray)
        groups: dict[str, tuple[ObjectModel, list[int], list[np.ndarray], list[int]]] = {}
        if ids is not None:
            for c, mid in zip(corners, ids.ravel()):
                counts["markers"] += 1
                own = self.db.owner(int(mid))
                if own is None:
                    counts["unknown_marker_ids"] += 1
                    continue
                obj, k = own
                g = groups.setdefault(obj.label, (obj, [], [], []))
                g[1].append(k)
                g[2].append(np.asarray(c, np.float64).reshape(4, 2))
                g[3].append(int(mid))
        if counts["markers"] == 0:
            self.totals["frames_without_markers"] += 1
        self.totals["unknown_marker_ids"] += counts["unknown_marker_ids"]

        h, w = gray.shape
        annotations: list[ObjectAnnotation] = []
        quads: list[np.ndarray] = []
        for obj, ks, cs, mids in groups.values():
            if len(ks) < self.params.min_markers:
                continue
            try:
                if method == "multi":
                    ann = self._annotate_multi(obj, ks, cs, mids, T_tc, w, h)
                else:
                    ann = self._annotate_single(obj, ks, cs, mids, T_tc, w, h)
            except cv2.error as exc:  # degenerate corner sets
                log.debug("PnP failed for %s: %s", obj.label, exc)
                ann = None
            if ann is None:
                counts["rejected_poses"] += 1
                continue
            annotations.append(ann)
            quads.extend(cs)
        counts["objects"] = len(annotations)
        self.totals["objects"] += len(annotations)
        self.totals["rejected_poses"] += counts["rejected_poses"]

        if method == "multi":
            masked, mask = self._mask_pedestals(img, annotations, background, quads)
        else:
            masked, mask = self._mask_noise(img, quads)
        return AnnotationResult(annotations, masked, mask, counts)

    def _solve(self, obj_pts: np.ndarray, img_pts: np.ndarray, square: bool) -> tuple[np.ndarray, float] | None:
        flag = cv2.SOLVEPNP_IPPE_SQUARE if square else cv2.SOLVEPNP_IPPE
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj_pts, img_pts, self.K, self.dist, flags=flag)
        if n == 0:
            return None
        best = int(np.argmin(np.asarray(errs).ravel()))
        rvec, tvec = rvecs[best], tvecs[best]
        if len(obj_pts) > 4:
            rvec, tvec = cv2.solvePnPRefineLM(obj_pts, img_pts, self.K, self.dist, rvec, tvec)
        proj, _ = cv2.projectPoints(obj_pts, rvec, tvec, self.K, self.dist)
        err = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img_pts) ** 2, axis=1))))
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = np.asarray(tvec).ravel()
        return T, err

    def _corners(self, obj: ObjectModel) -> np.ndarray:
        c = self._corner_cache.get(obj.label)
        if c is None:
            c = obj.corners_in_object()
            self._corner_cache[obj.label] = c
        return c

    def _annotate_multi(self, obj, ks, cs, mids, T_tc, w, h) -> ObjectAnnotation | None:
        corners_o = self._corners(obj)
        obj_pts = np.ascontiguousarray(corners_o[ks].reshape(-1, 3))
        img_pts = np.ascontiguousarray(np.concatenate(cs).reshape(-1, 2))
        sol = self._solve(obj_pts, img_pts, square=False)
        if sol is None:
            return None
        T_co, err = sol
        if err > self.params.max_reprojection_px or T_co[2, 3] <= 0:
            return None
        pts = np.vstack(self._shape_parts(obj))
        uv, z = self.project(pts, T_co)
        if np.any(z <= 1e-3):
            return None
        bbox, truncated = _clip_box(uv.min(0), uv.max(0), w, h)
        if bbox is None:
            return None
        return self._finish(obj, mids, T_co, T_tc, bbox, err, "multi", truncated)

    def _annotate_single(self, obj, ks, cs, mids, T_tc, w, h) -> ObjectAnnotation | None:
        # the best-seen marker alone (largest image area), as with one marker per object
        areas = [abs(cv2.contourArea(c.astype(np.float32))) for c in cs]
        i = int(np.argmax(areas))
        from arcell.perception.markers import marker_corners_local

        sol = self._solve(marker_corners_local(obj.pedestal.marker_size), cs[i], square=True)
        if sol is None:
            return None
        T_cm, err = sol
        if err > self.params.max_reprojection_px or T_cm[2, 3] <= 0:
            return None
        T_co = T_cm @ obj.marker_to_object(ks[i])
        # Eq 2.1 / 2.2: box from the object's w_o, l_o, h_o, its azimuth θ relative to the camera
        # and the camera's angle φ to the vertical, scaled to pixels at the box centre's depth
        pts = obj.shape_points(8)
        w_o = float(np.ptp(pts[:, 0]))
        l_o = float(np.ptp(pts[:, 1]))
        h_o = obj.height
        R = T_co[:3, :3]
        theta = math.atan2(R[1, 0], R[0, 0])  # object x axis in the image plane
        phi = math.acos(min(1.0, abs(float(R[:, 2] @ np.array([0, 0, -1.0])))))  # object z vs optical axis
        centre = (obj.shape_points(8)[:, :2].mean(0)).tolist() + [h_o / 2]
        uvc, zc = self.project(np.array([centre]), T_co)
        uc, vc = uvc[0]
        if zc[0] <= 1e-3:
            return None
        s = self.K[0, 0] / zc[0]
        m = self.params.bbox_margin_px
        wb = (w_o * abs(math.cos(theta)) + l_o * abs(math.sin(theta))) * s + m
        hb = (w_o * abs(math.sin(theta)) + l_o * abs(math.cos(theta)) + h_o * abs(math.sin(phi))) * s + m
        bbox, truncated = _clip_box(np.array([uc - wb / 2, vc - hb / 2]), np.array([uc + wb / 2, vc + hb / 2]),
                                    w, h)
        if bbox is None:
            return None
        return self._finish(obj, [mids[i]], T_co, T_tc, bbox, err, "single", truncated)

    def _finish(self, obj, mids, T_co, T_tc, bbox, err, method, truncated) -> ObjectAnnotation:
        if T_tc is not None:
            T_to = T_tc @ T_co
            az = math.degrees(math.atan2(T_to[1, 0], T_to[0, 0])) % 360.0
            pos = (float(T_to[0, 3] * 1000.0), float(T_to[1, 3] * 1000.0))
        else:
            # no table frame: the object's x axis measured in its own ground plane from the camera's
            # viewing direction projected onto that plane
            T_to = None
            R = T_co[:3, :3]
            view = R.T @ np.array([0.0, 0.0, 1.0])
            ref = math.atan2(view[1], view[0])
            az = math.degrees(-ref) % 360.0
            pos = None
        return ObjectAnnotation(obj.label, sorted(mids), T_co, T_to, bbox, az, azimuth_bin(az), pos, err, method,
                                truncated)

    # --- masks ---
    def pedestal_polygon(self, obj: ObjectModel, T_co: np.ndarray, n: int = 24) -> np.ndarray | None:
        """(m, 2) int32 convex polygon of the pedestal's image region (steps 1-3: rim points, ellipse fit)."""
        key = (obj.label, n)
        rims = self._rim_cache.get(key)
        if rims is None:
            inv = obj.pedestal_in_object()
            rims = [obj.pedestal.boundary(n, z=zr) @ inv[:3, :3].T + inv[:3, 3]
                    for zr in (0.0, -obj.pedestal.thickness)]
            self._rim_cache[key] = rims
        polys = []
        for rim in rims:
            uv, z = self.project(rim, T_co)
            if np.any(z <= 1e-3):
                return None
            (cx, cy), (a, b), ang = cv2.fitEllipse(uv.astype(np.float32))
            mg = 2 * self.params.mask_margin_px
            poly = cv2.ellipse2Poly((int(round(cx)), int(round(cy))),
                                    (int(math.ceil((a + mg) / 2)), int(math.ceil((b + mg) / 2))),
                                    int(round(ang)), 0, 360, 8)
            polys.append(poly)
        return cv2.convexHull(np.vstack(polys)).reshape(-1, 2)

    def object_silhouette(self, mask: np.ndarray, obj: ObjectModel, T_co: np.ndarray, value: int = 255) -> None:
        """Draw the projected approximate shape (step 4) into ``mask`` (uint8)."""
        for part in self._shape_parts(obj):
            uv, z = self.project(part, T_co)
            if np.any(z <= 1e-3):
                continue
            hull = cv2.convexHull(np.round(uv).astype(np.int32))
            cv2.fillConvexPoly(mask, hull, value)

    def _mask_pedestals(self, img, anns, background, quads=()) -> tuple[np.ndarray, np.ndarray]:
        h, w = img.shape[:2]
        out = img.copy()
        mask = np.zeros((h, w), np.uint8)
        if not anns or self.params.mask_mode == "none":
            return out, mask.astype(bool)
        keep = np.zeros((h, w), np.uint8)
        for a in anns:
            obj = self.db.get(a.label)
            poly = self.pedestal_polygon(obj, a.pose_camera)
            if poly is not None:
                cv2.fillConvexPoly(mask, poly, 255)
            self.object_silhouette(keep, obj, a.pose_camera)
        k = self.params.object_margin_px
        if k > 0:
            keep = cv2.erode(keep, cv2.getStructuringElement(cv2.MORPH_RECT, (2 * k + 1, 2 * k + 1)))
        # step 5: between the rim and the object's boundary
        cv2.bitwise_and(mask, cv2.bitwise_not(keep), dst=mask)
        # a detected marker is wholly visible: mask it even where the approximate shape (larger than
        # a non-convex part) claims its pixels
        for q in quads:
            c = q.mean(0)
            cv2.fillConvexPoly(mask, np.round(c + (q - c) * 1.35).astype(np.int32), 255)
        self._fill(out, mask, background)
        return out, mask.astype(bool)

    def _fill(self, out: np.ndarray, mask: np.ndarray, background) -> None:
        """Step 6: overwrite the pedestal region (mask, uint8) with the background (or a fallback fill)."""
        mode = self.params.mask_mode
        bg = background if background is not None else self.background
        if mode == "background" and bg is not None and bg.shape[:2] == out.shape[:2]:
            cv2.copyTo(np.ascontiguousarray(np.asarray(bg)[:, :, :3]), mask, out)
            return
        sel = mask > 0
        if mode == "noise":
            out[sel] = self.rng.integers(0, 256, size=(int(sel.sum()), 3), dtype=np.uint8)
            return
        # 'fill' (or no usable background): the median colour of a band around the region
        band = cv2.dilate(mask, np.ones((9, 9), np.uint8))
        band[sel] = 0
        src = out[band > 0]
        colour = np.median(src, axis=0).astype(np.uint8) if len(src) else np.array([128, 128, 128], np.uint8)
        out[sel] = colour

    def _mask_noise(self, img, quads) -> tuple[np.ndarray, np.ndarray]:
        """Single-marker method: uniform RGB noise over each detected marker (grown by a cell)."""
        h, w = img.shape[:2]
        out = img.copy()
        mask = np.zeros((h, w), np.uint8)
        for q in quads:
            c = q.mean(0)
            grown = c + (q - c) * 1.35  # one quiet-zone cell on each side of a 6-cell marker
            cv2.fillConvexPoly(mask, np.round(grown).astype(np.int32), 255)
        sel = mask > 0
        if self.params.mask_mode != "none":
            out[sel] = self.rng.integers(0, 256, size=(int(sel.sum()), 3), dtype=np.uint8)
        return out, sel


def _clip_box(lo, hi, w, h):
    x0, y0 = float(lo[0]), float(lo[1])
    x1, y1 = float(hi[0]), float(hi[1])
    truncated = x0 < 0 or y0 < 0 or x1 > w or y1 > h
    x0, x1 = max(0.0, x0), min(float(w), x1)
    y0, y1 = max(0.0, y0), min(float(h), y1)
    if x1 - x0 < 1 or y1 - y0 < 1:
        return None, truncated
    return (x0, y0, x1, y1), truncated


def _rigid(T) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"transform must be a finite (4, 4) matrix, got {T.shape}")
    return T


def annotate_frame(rgb: np.ndarray, intrinsics, db: ObjectDB | None = None, *,
                   camera_in_table: np.ndarray | None = None, background: np.ndarray | None = None,
                   method: str = "multi", params: AnnotatorParams | None = None,
                   stamp_ns: int = 0, frame_id: str = "") -> tuple[dict, np.ndarray]:
    """One frame -> (arcell.detections/1 data dict, masked training image (h, w, 3) uint8).

    For replaying bags: builds an Annotator each call; keep an ``Annotator`` for many frames.
    """
    p = params or AnnotatorParams()
    if p.method != method:
        p = dataclasses.replace(p, method=method)
    ann = Annotator(db, intrinsics, p, camera_in_table=camera_in_table, background=background)
    res = ann.annotate(rgb)
    return res.payload(stamp_ns, frame_id), res.masked
