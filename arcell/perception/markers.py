"""ArUco markers on a circular pedestal: dictionary, ring geometry, textures and OBJ meshes with explicit UVs.

Frames. The pedestal frame Σ_p sits at the centre of the pedestal's top face, z up; the
pedestal occupies -thickness <= z <= 0. The object stands on the top face; its frame Σ_o is
given by a per-object offset M_o^p (identity: object bottom centre = pedestal centre).
Marker k lies flat on the top face, centred at radius ``ring_radius`` and angle
``2πk/n``; its frame Σ_{v_k} has z up, y radially outward, x = y × z (tangential), which is the
OpenCV marker convention (corners TL, TR, BR, BL at (∓L/2, ±L/2, 0)).
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

log = logging.getLogger(__name__)

DICTIONARIES = {
    "DICT_4X4_50": cv2.aruco.DICT_4X4_50,
    "DICT_4X4_100": cv2.aruco.DICT_4X4_100,
    "DICT_4X4_250": cv2.aruco.DICT_4X4_250,
    "DICT_4X4_1000": cv2.aruco.DICT_4X4_1000,
    "DICT_5X5_1000": cv2.aruco.DICT_5X5_1000,
    "DICT_6X6_1000": cv2.aruco.DICT_6X6_1000,
}

DEFAULT_CACHE = Path.home() / ".cache" / "arcell" / "markers"


def dictionary(name: str) -> cv2.aruco.Dictionary:
    """The predefined ArUco dictionary called ``name`` (e.g. 'DICT_4X4_1000')."""
    if name not in DICTIONARIES:
        raise ValueError(f"unknown ArUco dictionary {name!r}; one of {sorted(DICTIONARIES)}")
    return cv2.aruco.getPredefinedDictionary(DICTIONARIES[name])


def dictionary_size(name: str) -> int:
    return int(dictionary(name).bytesList.shape[0])


def marker_corners_local(size: float) -> np.ndarray:
    """(4, 3) float: corners TL, TR, BR, BL of a marker of side ``size`` in its own frame (OpenCV order)."""
    h = size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True)
class Pedestal:
    """A circular pedestal with ``n_markers`` square markers in a ring on its top face (metres).

    Dissertation §2.3.4: 12 markers of 31 mm encircling the object on a thin 3-D printed disc.
    """

    radius: float = 0.113
    thickness: float = 0.003
    ring_radius: float = 0.090
    marker_size: float = 0.031
    n_markers: int = 12
    angle_offset_deg: float = 0.0

    def __post_init__(self):
        if self.n_markers < 1:
            raise ValueError("a pedestal needs at least one marker")
        if not (0 < self.marker_size and 0 < self.thickness and 0 < self.ring_radius < self.radius):
            raise ValueError(f"pedestal dimensions out of range: {self}")
        h = self.marker_size / 2
        if math.hypot(self.ring_radius + h, h) > self.radius + 1e-9:
            raise ValueError("markers stick out of the pedestal: raise radius or lower ring_radius")
        if self.n_markers > 1 and self.marker_gap() < self.marker_size / 6:
            # ArUco needs a white quiet zone of about one cell (side / 6 for 4x4 markers)
            raise ValueError("neighbouring markers too close: raise ring_radius or use fewer markers")

    def marker_gap(self) -> float:
        """Distance between the inner corners of neighbouring markers (metres; negative: overlap)."""
        h = self.marker_size / 2
        half = math.atan2(h, self.ring_radius - h)
        return (2 * math.pi / self.n_markers - 2 * half) * math.hypot(self.ring_radius - h, h)

    @property
    def inner_radius(self) -> float:
        """Free radius for the object inside the ring of markers."""
        return self.ring_radius - self.marker_size / 2

    def marker_angle(self, k: int) -> float:
        return 2 * math.pi * k / self.n_markers + math.radians(self.angle_offset_deg)

    def marker_pose(self, k: int) -> np.ndarray:
        """(4, 4) float: pose of marker k in the pedestal frame."""
        a = self.marker_angle(k)
        y = np.array([math.cos(a), math.sin(a), 0.0])
        z = np.array([0.0, 0.0, 1.0])
        x = np.cross(y, z)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2] = x, y, z
        T[:3, 3] = self.ring_radius * y
        return T

    def marker_corners(self, k: int) -> np.ndarray:
        """(4, 3) float: corners of marker k in the pedestal frame (OpenCV order)."""
        T = self.marker_pose(k)
        return marker_corners_local(self.marker_size) @ T[:3, :3].T + T[:3, 3]

    def all_corners(self) -> np.ndarray:
        """(n_markers, 4, 3) float."""
        return np.stack([self.marker_corners(k) for k in range(self.n_markers)])

    def boundary(self, n: int = 48, z: float = 0.0, margin: float = 0.0) -> np.ndarray:
        """(n, 3) float: points on the pedestal's rim circle at height z of the pedestal frame."""
        t = np.linspace(0, 2 * math.pi, n, endpoint=False)
        r = self.radius + margin
        return np.stack([r * np.cos(t), r * np.sin(t), np.full(n, z)], axis=1)


# --- textures and meshes (generated at run time into a cache dir) ---

def marker_image(dict_name: str, marker_id: int, px: int = 192, quiet_cells: int = 1) -> np.ndarray:
    """(px, px) uint8: the marker with a white quiet zone of ``quiet_cells`` cells on each side.

    The printed black square then spans the middle (cells) / (cells + 2 quiet) of the image, so
    callers that want a marker of side L print the image at L * (cells + 2 quiet) / cells.
    """
    d = dictionary(dict_name)
    if not 0 <= marker_id < d.bytesList.shape[0]:
        raise ValueError(f"marker id {marker_id} not in {dict_name}")
    cells = d.markerSize + 2
    total = cells + 2 * quiet_cells
    inner = int(round(px * cells / total))
    img = np.full((px, px), 255, np.uint8)
    m = cv2.aruco.generateImageMarker(d, int(marker_id), inner, borderBits=1)
    o = (px - inner) // 2
    img[o:o + inner, o:o + inner] = m
    return img


def _atlas_layout(n: int) -> tuple[int, int]:
    cols = int(math.ceil(math.sqrt(n + 1)))  # +1 keeps a white cell for the disc
    rows = int(math.ceil((n + 1) / cols))
    return rows, cols


def pedestal_atlas(dict_name: str, ids: list[int], cell_px: int = 192) -> np.ndarray:
    """(rows*cell_px, cols*cell_px, 3) uint8 RGB texture: one cell per marker (full marker square), rest white."""
    rows, cols = _atlas_layout(len(ids))
    atlas = np.full((rows * cell_px, cols * cell_px, 3), 255, np.uint8)
    d = dictionary(dict_name)
    for i, mid in enumerate(ids):
        r, c = divmod(i, cols)
        m = cv2.aruco.generateImageMarker(d, int(mid), cell_px, borderBits=1)
        atlas[r * cell_px:(r + 1) * cell_px, c * cell_px:(c + 1) * cell_px] = m[:, :, None]
    return atlas


def _cell_uv(i: int, rows: int, cols: int) -> tuple[float, float, float, float]:
    """(u0, v0, u1, v1) of atlas cell i with v = 0 at the bottom of the image (OBJ convention)."""
    r, c = divmod(i, cols)
    # half-texel insets keep nearest-neighbour lookups inside the cell
    eps = 0.5 / (cols * 192)
    u0, u1 = c / cols + eps, (c + 1) / cols - eps
    v1, v0 = 1 - r / rows - eps, 1 - (r + 1) / rows + eps
    return u0, v0, u1, v1


def pedestal_obj_text(ped: Pedestal, n_ids: int, segments: int = 64, lift: float = 0.0003) -> str:
    """Wavefront OBJ of the pedestal disc plus one thin quad per marker with atlas UVs.

    The disc (-thickness <= z <= 0) maps to the atlas' white cell; marker k's top quad, lifted by
    ``lift`` above the disc, maps to atlas cell k so that image top-left lands on corner TL.
    """
    rows, cols = _atlas_layout(n_ids)
    white = _cell_uv(rows * cols - 1, rows, cols)
    wu, wv = (white[0] + white[2]) / 2, (white[1] + white[3]) / 2
    v: list[tuple[float, float, float]] = []
    vt: list[tuple[float, float]] = [(wu, wv)]
    f: list[str] = []

    def add_v(p) -> int:
        v.append(tuple(float(x) for x in p))
        return len(v)

    # disc: top fan, bottom fan, side quads, all white (vt index 1)
    t = np.linspace(0, 2 * math.pi, segments, endpoint=False)
    top_c = add_v((0, 0, 0))
    bot_c = add_v((0, 0, -ped.thickness))
    top = [add_v((ped.radius * math.cos(a), ped.radius * math.sin(a), 0)) for a in t]
    bot = [add_v((ped.radius * math.cos(a), ped.radius * math.sin(a), -ped.thickness)) for a in t]
    for i in range(segments):
        j = (i + 1) % segments
        f.append(f"f {top_c}/1 {top[i]}/1 {top[j]}/1")
        f.append(f"f {bot_c}/1 {bot[j]}/1 {bot[i]}/1")
        f.append(f"f {bot[i]}/1 {bot[j]}/1 {top[j]}/1")
        f.append(f"f {bot[i]}/1 {top[j]}/1 {top[i]}/1")
    # marker quads (TL, TR, BR, BL) counter-clockwise seen from above: BL, BR, TR, TL
    for k in range(min(ped.n_markers, n_ids)):
        c = ped.marker_corners(k)
        c[:, 2] = lift
        u0, v0, u1, v1 = _cell_uv(k, rows, cols)
        ids = [add_v(p) for p in c]
        base = len(vt)
        vt += [(u0, v1), (u1, v1), (u1, v0), (u0, v0)]  # TL, TR, BR, BL
        tl, tr, br, bl = ids
        ttl, ttr, tbr, tbl = base + 1, base + 2, base + 3, base + 4
        f.append(f"f {bl}/{tbl} {br}/{tbr} {tr}/{ttr}")
        f.append(f"f {bl}/{tbl} {tr}/{ttr} {tl}/{ttl}")
    lines = ["# arcell pedestal (generated)", "o pedestal"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
    lines += [f"vt {a:.6f} {b:.6f}" for a, b in vt]
    lines += f
    return "\n".join(lines) + "\n"


def write_pedestal_assets(ped: Pedestal, dict_name: str, ids: list[int],
                          cache_dir: str | Path | None = None) -> tuple[Path, Path]:
    """Write (or reuse) the pedestal OBJ and its PNG atlas; return (obj_path, png_path).

    Files are keyed by a hash of the geometry and ids, so the cache is safe to share.
    """
    if len(ids) != ped.n_markers:
        raise ValueError(f"pedestal has {ped.n_markers} markers, got {len(ids)} ids")
    cache = Path(cache_dir) if cache_dir is not None else DEFAULT_CACHE
    cache.mkdir(parents=True, exist_ok=True)
    key = hashlib.sha1(repr((ped, dict_name, list(ids), 2)).encode()).hexdigest()[:16]
    obj_path, png_path = cache / f"pedestal_{key}.obj", cache / f"pedestal_{key}.png"
    if not (obj_path.exists() and png_path.exists()):
        atlas = pedestal_atlas(dict_name, list(ids))
        tmp_png = png_path.with_suffix(f".{os.getpid()}.tmp.png")
        cv2.imwrite(str(tmp_png), cv2.cvtColor(atlas, cv2.COLOR_RGB2BGR))
        tmp_png.replace(png_path)
        tmp_obj = obj_path.with_suffix(f".{os.getpid()}.tmp")
        tmp_obj.write_text(pedestal_obj_text(ped, len(ids)))
        tmp_obj.replace(obj_path)
        log.debug("wrote pedestal assets %s", obj_path)
    return obj_path, png_path


def marker_cells(dict_name: str, marker_id: int) -> np.ndarray:
    """(c, c) bool: True where marker ``marker_id`` is black, border included (c = bits + 2)."""
    d = dictionary(dict_name)
    if not 0 <= marker_id < d.bytesList.shape[0]:
        raise ValueError(f"marker id {marker_id} not in {dict_name}")
    c = d.markerSize + 2
    return cv2.aruco.generateImageMarker(d, int(marker_id), c, borderBits=1) < 128


def black_cells_obj_text(ped: Pedestal, dict_name: str, ids: list[int], lift: float = 0.0004) -> str:
    """Wavefront OBJ of the markers' black cells as flat quads (z = ``lift``) in the pedestal frame.

    Markers as geometry instead of a texture: renders identically with TinyRenderer and the EGL
    plugin (whose texture ids were unreliable here with several textured bodies).
    """
    v: list[str] = []
    f: list[str] = []
    for k, mid in enumerate(ids[:ped.n_markers]):
        cells = marker_cells(dict_name, int(mid))
        n = cells.shape[0]
        s = ped.marker_size / n
        T = ped.marker_pose(k)
        # row r (top = +y), column c (left = -x) of the marker image
        for r in range(n):
            c = 0
            while c < n:
                if not cells[r, c]:
                    c += 1
                    continue
                c0 = c
                while c < n and cells[r, c]:
                    c += 1  # merge a horizontal run into one quad
                x0, x1 = -ped.marker_size / 2 + c0 * s, -ped.marker_size / 2 + c * s
                y1, y0 = ped.marker_size / 2 - r * s, ped.marker_size / 2 - (r + 1) * s
                quad = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float)
                pts = quad @ T[:3, :3].T + T[:3, 3]
                pts[:, 2] = lift
                base = len(v)
                v += [f"v {p[0]:.6f} {p[1]:.6f} {p[2]:.6f}" for p in pts]
                f.append(f"f {base + 1} {base + 2} {base + 3}")
                f.append(f"f {base + 1} {base + 3} {base + 4}")
    return "# arcell pedestal marker cells (generated)\no markers\n" + "\n".join(v + f) + "\n"


def disc_obj_text(ped: Pedestal, segments: int = 64) -> str:
    """Wavefront OBJ of the plain pedestal disc (-thickness <= z <= 0) in the pedestal frame."""
    t = np.linspace(0, 2 * math.pi, segments, endpoint=False)
    v = ["v 0 0 0", f"v 0 0 {-ped.thickness:.6f}"]
    v += [f"v {ped.radius * math.cos(a):.6f} {ped.radius * math.sin(a):.6f} 0" for a in t]
    v += [f"v {ped.radius * math.cos(a):.6f} {ped.radius * math.sin(a):.6f} {-ped.thickness:.6f}" for a in t]
    f = []
    for i in range(segments):
        j = (i + 1) % segments
        ti, tj, bi, bj = 3 + i, 3 + j, 3 + segments + i, 3 + segments + j
        f += [f"f 1 {ti} {tj}", f"f 2 {bj} {bi}", f"f {bi} {bj} {tj}", f"f {bi} {tj} {ti}"]
    return "# arcell pedestal disc (generated)\no disc\n" + "\n".join(v + f) + "\n"


def write_pedestal_geometry(ped: Pedestal, dict_name: str, ids: list[int],
                            cache_dir: str | Path | None = None) -> tuple[Path, Path]:
    """Write (or reuse) the disc OBJ and the black-cells OBJ; return (disc_path, cells_path)."""
    if len(ids) != ped.n_markers:
        raise ValueError(f"pedestal has {ped.n_markers} markers, got {len(ids)} ids")
    cache = Path(cache_dir) if cache_dir is not None else DEFAULT_CACHE
    cache.mkdir(parents=True, exist_ok=True)
    key = hashlib.sha1(repr((ped, dict_name, list(ids), "geom1")).encode()).hexdigest()[:16]
    disc, cells = cache / f"disc_{key}.obj", cache / f"cells_{key}.obj"
    for path, text in ((disc, lambda: disc_obj_text(ped)), (cells, lambda: black_cells_obj_text(ped, dict_name,
                                                                                                 ids))):
        if not path.exists():
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(text())
            tmp.replace(path)
    return disc, cells


def draw_pedestal_top(ped: Pedestal, dict_name: str, ids: list[int], px_per_m: float = 4000.0) -> np.ndarray:
    """(n, n) uint8 top view of the pedestal (white disc, black cells, grey outside).

    Pixel (u, v) shows the pedestal-frame point ((u + 0.5 - n/2) / px_per_m, (n/2 - v - 0.5) / px_per_m):
    x right, y up. For synthetic (renderer-free) tests: warp it into a camera with a homography.
    """
    n = int(math.ceil(2 * ped.radius * px_per_m)) + 4
    img = np.full((n, n), 128, np.uint8)
    c = n / 2
    cv2.circle(img, (int(round(c)), int(round(c))), int(ped.radius * px_per_m), 245, -1, lineType=cv2.LINE_AA)
    for k, mid in enumerate(ids[:ped.n_markers]):
        cells = marker_cells(dict_name, int(mid))
        m = cells.shape[0]
        size_px = int(round(ped.marker_size * px_per_m))
        tile = cv2.resize(np.where(cells, 0, 245).astype(np.uint8), (size_px, size_px),
                          interpolation=cv2.INTER_NEAREST)
        # tile pixel (a, b) -> marker-frame (x, y) -> pedestal frame -> top-view pixel
        T = ped.marker_pose(k)
        s = ped.marker_size / size_px
        A = np.array([[s, 0, -ped.marker_size / 2 + s / 2], [0, -s, ped.marker_size / 2 - s / 2], [0, 0, 1]])
        B = np.array([[T[0, 0], T[0, 1], T[0, 3]], [T[1, 0], T[1, 1], T[1, 3]], [0, 0, 1]])
        C = np.array([[px_per_m, 0, c - 0.5], [0, -px_per_m, c - 0.5], [0, 0, 1]])
        M = (C @ B @ A)[:2]
        warped = cv2.warpAffine(tile, M, (n, n), flags=cv2.INTER_NEAREST, borderValue=255)
        area = cv2.warpAffine(np.full_like(tile, 255), M, (n, n), flags=cv2.INTER_NEAREST, borderValue=0)
        img[area > 0] = warped[area > 0]
        del m
    return img


def render_pedestal_plane(ped: Pedestal, dict_name: str, ids: list[int], K: np.ndarray, T_cam_ped: np.ndarray,
                          size: tuple[int, int] = (640, 480), background: int = 110,
                          px_per_m: float = 4000.0) -> np.ndarray:
    """(h, w, 3) uint8: the pedestal's top face seen by a pinhole camera (a homography, no renderer).

    T_cam_ped : (4, 4) float, the pedestal frame in the camera optical frame
    """
    top = draw_pedestal_top(ped, dict_name, ids, px_per_m)
    n = top.shape[0]
    c = n / 2
    A = np.array([[1 / px_per_m, 0, (0.5 - c) / px_per_m], [0, -1 / px_per_m, (c - 0.5) / px_per_m], [0, 0, 1]])
    P = np.asarray(K, float) @ np.c_[T_cam_ped[:3, 0], T_cam_ped[:3, 1], T_cam_ped[:3, 3]]
    H = P @ A
    w, h = size
    warped = cv2.warpPerspective(top, H, (w, h), flags=cv2.INTER_AREA, borderValue=background)
    return np.repeat(warped[:, :, None], 3, axis=2)
