"""The hand-eye look before a pick: a presented part's azimuth (and position) refined from the hand-eye camera.

ROS-free. The overhead detector gives the part's position (Eq 2.4) and an azimuth that is only as good as the
overhead silhouette shows it (a washer on edge, a near-round pulley: not at all). Before the grasp the camera
arm hovers over the detected position and looks down at the part (:func:`view_poses`); the part is cut out of
the hand-eye image against the colours around it (:func:`segment`), and the part's mesh, rendered at the
believed pose turned about the vertical and shifted on the table (:func:`silhouette`), is matched to that
silhouette (:func:`refine`): a coarse sweep of turns, then a local search of (turn, x, y) on the soft
overlap of a 4x supersampled render with the cut-out.

The grasp's tolerance on the azimuth depends on the part (:func:`vertical_symmetry`, :func:`azimuth_error`):
a part symmetric about the vertical through it (a screw standing up) needs no azimuth at all, a part with
k-fold symmetry about it (a washer on edge: 2, a hex nut lying flat: 6) is the same part every 360/k
degrees, so its error is taken modulo 360/k; any other needs the cell's angle tolerance.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import math

import numpy as np

from sim.cameras import look_at

log = logging.getLogger(__name__)

MAX_FOLD = 36  # the highest k-fold symmetry looked for (a 36-tooth pulley: 10 degrees)


def _rot_about(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _key(verts: np.ndarray, faces: np.ndarray, up: np.ndarray) -> str:
    h = hashlib.sha1(np.ascontiguousarray(verts, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    h.update(np.round(np.asarray(up, float), 6).tobytes())
    return h.hexdigest()


def vertical_symmetry(verts: np.ndarray, faces: np.ndarray, R_world: np.ndarray, tol: float | None = None) -> int:
    """The order of the part's rotational symmetry about the world vertical through its centre, the part held
    in orientation ``R_world`` (3, 3): 0 for any turn (symmetric about the vertical), 1 for none, else the
    largest k <= MAX_FOLD with the part the same after a 360/k degree turn. ``verts`` (n, 3), ``faces`` (m, 3)
    in the part frame. Same after a turn: surface points turned lie within ``tol`` of the surface (default
    0.2 % of the part's size, at least 0.05 mm: the facets of a round part). A vertical within 3 degrees of
    one of the part's axes is taken as that axis (the assembly's small tilt)."""
    up = np.asarray(R_world, float).T @ np.array([0.0, 0.0, 1.0])  # the world vertical in the part frame
    i = int(np.argmax(np.abs(up)))
    if abs(up[i]) > math.cos(math.radians(3.0)):  # a part axis, but for the assembly's small tilt: that axis
        up = np.eye(3)[i] * np.sign(up[i])
    return _symmetry(_key(verts, faces, up), np.asarray(verts, float), np.asarray(faces, np.int64), up, tol)


_SYM: dict[tuple[str, float | None], int] = {}  # per mesh and vertical: the symmetry, computed once


def _symmetry(key: str, verts, faces, up, tol) -> int:
    if (key, tol) in _SYM:
        return _SYM[(key, tol)]
    import trimesh

    mesh = trimesh.Trimesh(verts, faces, process=False)
    size = float(np.linalg.norm(mesh.extents))
    tol = max(5e-5, 0.002 * size) if tol is None else float(tol)
    area = mesh.area_faces
    centre = (mesh.triangles_center * area[:, None]).sum(axis=0) / max(area.sum(), 1e-12)
    rng = np.random.default_rng(0)
    pts, _ = trimesh.sample.sample_surface(mesh, 160, seed=int(rng.integers(1 << 31)))
    pts = np.vstack([pts, verts[rng.choice(len(verts), min(len(verts), 96), replace=False)]])
    pq = trimesh.proximity.ProximityQuery(mesh)

    def same_after(angle: float) -> bool:
        R = _rot_about(up, angle)
        moved = (pts - centre) @ R.T + centre
        return float(np.max(np.abs(pq.signed_distance(moved)))) <= tol

    if all(same_after(a) for a in (0.7137, 2.0191, 3.3)):  # turns of no finite order: any turn
        k = 0
    else:
        k = next((k for k in range(MAX_FOLD, 1, -1) if same_after(2 * math.pi / k)), 1)
        k = 0 if k == MAX_FOLD else k  # the same every 10 degrees: round (a facetted cylinder)
    _SYM[(key, tol)] = k
    return k


def azimuth_error(E: np.ndarray, fold: int) -> float | None:
    """The turn about the vertical, degrees, of the relative rotation ``E`` (3, 3) = R_believed R_true^T,
    modulo the part's ``fold`` (:func:`vertical_symmetry`): None for a part symmetric about the vertical."""
    if fold == 0:
        return None
    a = math.degrees(math.atan2(E[1, 0], E[0, 0]))
    if fold > 1:
        p = 360.0 / fold
        a = (a + p / 2) % p - p / 2
    return a


def turned(T: np.ndarray, centre: np.ndarray, angle: float, shift=(0.0, 0.0)) -> np.ndarray:
    """(4, 4) pose ``T`` turned by ``angle`` rad about the vertical through ``centre`` (3,), then shifted on
    the table by ``shift`` (2,) m."""
    c, s = math.cos(angle), math.sin(angle)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = np.array(T, dtype=float, copy=True)
    out[:3, :3] = Rz @ out[:3, :3]
    out[:3, 3] = Rz @ (out[:3, 3] - centre) + centre
    out[:2, 3] += np.asarray(shift, float)
    return out


def part_centre(verts: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(3,) world centre of the part's axis-aligned box at pose T."""
    v = np.asarray(verts, float) @ T[:3, :3].T + T[:3, 3]
    return (v.min(axis=0) + v.max(axis=0)) / 2


def view_poses(centre: np.ndarray, size: float, toward_xy, f_px: float, image_px: int,
               elevations=(70.0, 55.0, 40.0), fill: float = 0.55, near: float = 0.16, far: float = 0.36,
               sides=(0.0,)) -> list[np.ndarray]:
    """Candidate hand-eye camera poses (4, 4 world_T_optical) looking at ``centre`` (3,), from the side of
    ``toward_xy`` (2,) (the camera arm's base: what it can reach), steepest first. The distance makes the
    part's ``size`` (m) fill ``fill`` of the image's ``image_px`` (its smaller side) at focal ``f_px``,
    within [near, far] m; each elevation at that distance and at ``far``; ``sides``: the directions, degrees
    about the vertical from the one towards ``toward_xy``, each in turn."""
    c = np.asarray(centre, float)
    hor0 = np.array([toward_xy[0] - c[0], toward_xy[1] - c[1], 0.0])
    hor0 = hor0 / max(np.linalg.norm(hor0), 1e-9)
    d = float(np.clip(size * f_px / (fill * image_px), near, far))
    out = []
    for side in sides:
        hor = _rot_about(np.array([0.0, 0.0, 1.0]), math.radians(side)) @ hor0
        for dist in dict.fromkeys((d, far)):
            for e in elevations:
                e = math.radians(e)
                eye = c + dist * (math.cos(e) * hor + np.array([0.0, 0.0, math.sin(e)]))
                out.append(look_at(eye, c, up=(-hor[0], -hor[1], 0.0)))
    return out


def _roi(K: np.ndarray, T_cam: np.ndarray, verts: np.ndarray, T: np.ndarray, image_wh) -> tuple | None:
    """The window (u0, v0, u1, v1) around the part at T in the image, with room for the search; None when the
    part is not wholly in the image."""
    uv = _project(K, T_cam, np.asarray(verts, float) @ T[:3, :3].T + T[:3, 3])
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    w_img, h_img = image_wh
    if lo[0] < 0 or lo[1] < 0 or hi[0] > w_img or hi[1] > h_img:
        return None
    pad = int(math.ceil(0.35 * float(np.max(hi - lo)) + 16))
    return (int(max(lo[0] - pad, 0)), int(max(lo[1] - pad, 0)), int(min(hi[0] + pad, w_img)),
            int(min(hi[1] + pad, h_img)))


def distinguishability(shaded: ShadedTemplates, K, T_cam, verts, faces, T: np.ndarray, turn_deg: float = 2.0
                       ) -> float:
    """How much a turn of ±turn_deg changes the part's shaded render from this camera: 1 - the gradient
    correlation of the two renders over both masks (0: the view cannot tell them apart)."""
    import cv2

    roi = _roi(K, T_cam, verts, T, (int(round(2 * K[0, 2])), int(round(2 * K[1, 2]))))
    if roi is None:
        return 0.0
    c = part_centre(verts, T)
    ga, ma = shaded.render(verts, faces, turned(T, c, math.radians(turn_deg)), K, T_cam, roi)
    gb, mb = shaded.render(verts, faces, turned(T, c, -math.radians(turn_deg)), K, T_cam, roi)
    m = cv2.erode((ma & mb).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    return 1.0 - _gradient_ncc(_grad(ga), _grad(gb), m)


def _project(K: np.ndarray, T_cam: np.ndarray, pts: np.ndarray) -> np.ndarray:
    T = np.linalg.inv(T_cam)
    pc = pts @ T[:3, :3].T + T[:3, 3]
    z = np.maximum(pc[:, 2], 1e-6)
    return np.stack([K[0, 0] * pc[:, 0] / z + K[0, 2], K[1, 1] * pc[:, 1] / z + K[1, 2]], axis=1)


def silhouette(K: np.ndarray, T_cam: np.ndarray, verts: np.ndarray, faces: np.ndarray, T_part: np.ndarray,
               roi: tuple[int, int, int, int], ss: int = 4) -> np.ndarray:
    """(h, w) float32 in [0, 1]: the share of each pixel of ``roi`` (u0, v0, u1, v1) that the part's mesh at
    T_part covers in the camera (K (3, 3), T_cam world_T_optical), from a ``ss`` x supersampled fill."""
    import cv2

    u0, v0, u1, v1 = roi
    w, h = u1 - u0, v1 - v0
    uv = _project(K, T_cam, np.asarray(verts, float) @ T_part[:3, :3].T + T_part[:3, 3])
    uv = (uv - [u0, v0]) * ss
    big = np.zeros((h * ss, w * ss), np.uint8)
    # one triangle at a time: fillPoly of many overlapping polygons fills by parity (two layers: a hole)
    for t in np.round(uv[np.asarray(faces)] * 4).astype(np.int32):  # 2 fractional bits
        cv2.fillConvexPoly(big, t, 255, lineType=cv2.LINE_8, shift=2)
    return cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0


def _codes(rgb: np.ndarray) -> np.ndarray:
    q = (np.asarray(rgb, np.uint8) // 16).astype(np.int32)
    return (q[..., 0] * 16 + q[..., 1]) * 16 + q[..., 2]


def segment(rgb: np.ndarray, expect: np.ndarray, margin_px: int, ring: np.ndarray | None = None) -> np.ndarray:
    """(h, w) bool: the pixels of ``rgb`` (h, w, 3) uint8 whose colour is none of the background's, where the
    background is what lies further than ``margin_px`` from ``expect`` (h, w) bool, the part as believed,
    and ``ring`` ((n, 3) uint8 pixels from around the window, e.g. what a wide search leaves no room for in it)
    (colours quantised to 16 levels a channel, a level of slack each way), kept where connected to the
    neighbourhood of ``expect``."""
    import cv2

    code = _codes(rgb)
    ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin_px + 1, 2 * margin_px + 1))
    near = cv2.dilate(expect.astype(np.uint8), ker) > 0
    bg = code[~near]
    if ring is not None and len(ring):
        bg = np.concatenate([bg, _codes(np.asarray(ring, np.uint8).reshape(-1, 1, 3)).reshape(-1)])
    fg = np.zeros(code.shape, bool)
    if bg.size < 20:
        return fg
    counts = np.bincount(bg, minlength=4096).reshape(16, 16, 16)
    keep = counts >= max(3, 0.002 * bg.size)
    grown = keep.copy()  # one level of slack each way (shading, noise at a bin's edge)
    for ax in range(3):
        for sh in (-1, 1):
            grown |= np.roll(keep, sh, axis=ax) & ~_edge(ax, sh)
    fg = ~grown.reshape(-1)[code]
    fg &= near
    n, lab = cv2.connectedComponents(fg.astype(np.uint8), connectivity=8)
    if n <= 1:
        return fg
    hit = np.unique(lab[expect & fg])
    hit = hit[hit > 0]
    if not hit.size:  # nothing of it under the believed part: the largest region near it
        sizes = np.bincount(lab.reshape(-1), minlength=n)[1:]
        hit = np.array([int(np.argmax(sizes)) + 1])
    return np.isin(lab, hit)


@functools.lru_cache(maxsize=6)
def _edge(ax: int, sh: int) -> np.ndarray:
    """Bins np.roll wrapped around into (no slack across the ends of a channel)."""
    m = np.zeros((16, 16, 16), bool)
    idx = [slice(None)] * 3
    idx[ax] = 0 if sh > 0 else 15
    m[tuple(idx)] = True
    return m


def refine(rgb: np.ndarray, K: np.ndarray, T_cam: np.ndarray, verts: np.ndarray, faces: np.ndarray,
           T_believed: np.ndarray, fold: int = 1, search_deg: float = 20.0, search_mm: float = 6.0,
           shaded: ShadedTemplates | None = None, position_only: bool = False) -> tuple[np.ndarray | None, dict]:
    """The part's pose from one hand-eye image: (T (4, 4) | None, info). T is ``T_believed`` turned about the
    vertical through its centre and shifted on the table so that the mesh's silhouette best overlaps the part
    cut out of ``rgb`` (h, w, 3) (K (3, 3), T_cam (4, 4) world_T_optical of the image). ``fold``: the part's
    symmetry about the vertical (:func:`vertical_symmetry`): turns are searched within ±min(search_deg,
    180/fold). None (with info['why']) when the part is not in view, too small, or the match is not clear:
    overlap (soft IoU) under 0.6, or no turn better than another (a silhouette that does not show it). With
    ``shaded`` (:class:`ShadedTemplates`) a round outline's turn is taken from the shading inside it instead:
    the mesh rendered shaded at each turn, its inner gradients correlated with the image's. ``position_only``:
    a part symmetric about the vertical (fold 0) is still found, its shift alone (T keeps the believed azimuth,
    which cannot matter); otherwise such a part gives None."""
    if fold == 0 and not position_only:
        return None, {"why": "symmetric about the vertical: no azimuth to see"}
    h_img, w_img = rgb.shape[:2]
    c = part_centre(verts, T_believed)
    span = 0.0 if fold == 0 else math.radians(min(search_deg, 180.0 / max(fold, 1)))
    uv = _project(K, T_cam, np.asarray(verts, float) @ T_believed[:3, :3].T + T_believed[:3, 3])
    ext = float(np.max(uv.max(axis=0) - uv.min(axis=0)))
    if ext < 12:
        return None, {"why": f"the part spans {ext:.0f} px in the hand-eye image"}
    if uv.min() < 0 or uv[:, 0].max() > w_img or uv[:, 1].max() > h_img:
        return None, {"why": "the part is not wholly in the hand-eye image"}
    # where the part may be: its silhouettes turned across the span (every 10 degrees at most), grown by what a
    # shift of search_mm and the turn between two of them move the outline; the window keeps a ring of
    # background beyond that
    shift_px = search_mm * 1e-3 * K[0, 0] / max(float(np.linalg.norm(T_cam[:3, 3] - c)), 1e-3)
    turns = np.linspace(-span, span, max(2, int(math.ceil(2 * span / math.radians(10.0)))) + 1)
    swept = np.vstack([_project(K, T_cam, np.asarray(verts, float) @ T[:3, :3].T + T[:3, 3])
                       for T in (turned(T_believed, c, a) for a in turns)])
    lo, hi = swept.min(axis=0), swept.max(axis=0)
    r_px = shift_px + ext * math.sin(float(turns[1] - turns[0]) / 4)
    pad = int(math.ceil(r_px + max(16.0, 0.25 * ext)))
    roi = (int(max(lo[0] - pad, 0)), int(max(lo[1] - pad, 0)), int(min(hi[0] + pad, w_img)),
           int(min(hi[1] + pad, h_img)))
    if roi[2] - roi[0] < 8 or roi[3] - roi[1] < 8:
        return None, {"why": "the part is not wholly in the hand-eye image"}
    crop = rgb[roi[1]:roi[3], roi[0]:roi[2]]
    expect = np.zeros(crop.shape[:2], bool)
    for a in turns:
        expect |= silhouette(K, T_cam, verts, faces, turned(T_believed, c, a), roi, ss=1) > 0.5
    # the background's colours also from a band around the window; the part lies wholly inside the window
    band = int(math.ceil(max(24.0, 0.25 * ext)))
    outer = np.zeros(rgb.shape[:2], bool)
    outer[max(roi[1] - band, 0):roi[3] + band, max(roi[0] - band, 0):roi[2] + band] = True
    outer[roi[1]:roi[3], roi[0]:roi[2]] = False
    obs = segment(crop, expect, int(math.ceil(r_px + 3)), ring=rgb[outer]).astype(np.float32)
    if obs.sum() < 20:
        return None, {"why": "no part pixels in the hand-eye image"}
    # px per metre of a shift on the table (the local Jacobian of the centre's image)
    p0 = _project(K, T_cam, c[None])[0]
    J = np.stack([_project(K, T_cam, (c + [1e-3, 0, 0])[None])[0] - p0,
                  _project(K, T_cam, (c + [0, 1e-3, 0])[None])[0] - p0], axis=1) * 1e3  # (2, 2) px / m
    Jinv = np.linalg.pinv(J)
    ys, xs = np.nonzero(obs)
    obs_c = np.array([xs.mean(), ys.mean()])

    def render(a: float, s) -> np.ndarray:
        return silhouette(K, T_cam, verts, faces, turned(T_believed, c, a, s), roi)

    def iou(t: np.ndarray) -> float:
        inter = float(np.minimum(t, obs).sum())
        return inter / max(float(np.maximum(t, obs).sum()), 1e-9)

    def centred(a: float) -> np.ndarray:  # the shift that puts the silhouette's centroid on the cut-out's
        s = np.zeros(2)
        for _ in range(2):
            t = render(a, s)
            m = t.sum()
            if m < 1:
                break
            yy, xx = np.mgrid[0:t.shape[0], 0:t.shape[1]]
            tc = np.array([(xx * t).sum() / m, (yy * t).sum() / m])
            s = s + Jinv @ (obs_c - tc)
            if np.linalg.norm(s) > search_mm * 1e-3:
                s *= search_mm * 1e-3 / np.linalg.norm(s)
        return s

    step = math.radians(1.0)
    angles = np.arange(-span, span + 1e-9, step)
    sweep = []
    for a in angles:
        s = centred(a)
        sweep.append((iou(render(a, s)), a, s))
    scores = np.array([x[0] for x in sweep])
    best = int(np.argmax(scores))
    _, a0, s0 = sweep[best]

    from scipy.optimize import minimize

    scale = np.array([math.radians(0.5), 0.5e-3, 0.5e-3])
    n_free = 2 if span == 0.0 else 3  # no turn to search: the shift alone (x, y)

    def cost(z):
        a, sx, sy = np.concatenate([np.zeros(3 - n_free), z]) * scale
        return -iou(render(a0 + a, s0 + [sx, sy]))

    res = minimize(cost, np.zeros(n_free), method="Nelder-Mead",
                   options={"xatol": 0.02, "fatol": 1e-5, "maxfev": 160,
                            "initial_simplex": np.vstack([np.zeros(n_free), np.eye(n_free)])})
    da, sx, sy = np.concatenate([np.zeros(3 - n_free), res.x]) * scale
    a, s = a0 + da, s0 + np.array([sx, sy])
    score = -float(res.fun)
    spread = float(scores.max() - np.percentile(scores, 10)) if len(scores) > 2 else 0.0
    info = {"iou": round(score, 3), "turn_deg": round(math.degrees(a), 2),
            "shift_mm": [round(float(v) * 1e3, 2) for v in s], "span_deg": round(math.degrees(span), 1),
            "sweep_spread": round(spread, 3), "part_px": int(obs.sum()), "extent_px": round(ext, 1)}
    if score < 0.6:
        return None, {**info, "why": f"the silhouette overlaps the cut-out by {score:.2f} (under 0.6)"}
    # a clear turn: the sweep's best beats turns a few degrees away (a near-round silhouette does not)
    far = np.abs(angles - angles[best]) >= math.radians(4.0)
    if far.any() and scores.max() - scores[far].max() < 0.01:
        if shaded is None:
            return None, {**info, "why": "the silhouette does not show the turn (as good 4 degrees away)"}
        # the outline is round: the turn from the part's shading inside it (holes, faces) against the mesh
        # rendered shaded, at the silhouette's position
        a, match = _shaded_turn(shaded, crop, obs > 0.5, K, T_cam, verts, faces, T_believed, c, s, span, roi)
        info.update(shaded=match)
        if a is None:
            return None, {**info, "why": "neither the silhouette nor the shading shows the turn"}
        info["turn_deg"] = round(math.degrees(a), 2)
    return turned(T_believed, c, a, s), info


def _grad(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    return cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)


def _gradient_ncc(a: tuple, b: tuple, m: np.ndarray) -> float:
    """Normalised correlation of two images' gradient fields (gx, gy) over the pixels ``m``: 1 alike, 0 unrelated
    (the same shapes in a different shading model or light still correlate)."""
    if m.sum() < 10:
        return 0.0
    ax, ay, bx, by = a[0][m], a[1][m], b[0][m], b[1][m]
    den = math.sqrt(float((ax * ax + ay * ay).sum()) * float((bx * bx + by * by).sum()))
    return float((ax * bx + ay * by).sum()) / den if den > 1e-9 else 0.0


def _shaded_turn(shaded, crop, cut, K, T_cam, verts, faces, T_believed, c, shift, span, roi):
    """The turn whose shaded render's inner gradients best match the image's inside the part, and the match
    figures; (None, figures) when no turn stands out (best within 0.02 of one 4 degrees or more away)."""
    import cv2

    obs = _grad(cv2.cvtColor(np.ascontiguousarray(crop), cv2.COLOR_RGB2GRAY).astype(np.float32))
    inner = cv2.erode(cut.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0

    def score(a: float) -> float:
        g, m = shaded.render(verts, faces, turned(T_believed, c, a, shift), K, T_cam, roi)
        return _gradient_ncc(_grad(g), obs, inner & (cv2.erode(m.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0))

    angles = np.arange(-span, span + 1e-9, math.radians(1.0))
    sc = np.array([score(a) for a in angles])
    best = int(np.argmax(sc))
    fine = np.arange(angles[best] - math.radians(1.0), angles[best] + math.radians(1.01), math.radians(0.2))
    fs = np.array([score(a) for a in fine])
    far = np.abs(angles - angles[best]) >= math.radians(4.0)
    margin = float(sc[best] - sc[far].max()) if far.any() else 0.0
    figures = {"ncc": round(float(fs.max()), 3), "margin": round(margin, 3)}
    if margin < 0.02:
        return None, figures
    if span < math.pi - 1e-6 and (best <= 1 or best >= len(angles) - 2):
        # the best at the end of the span searched is no peak: the score rises on past it, towards turns the part
        # was not presented at (motor_pulley: -19 degrees 'found' where no view shows its turn)
        return None, {**figures, "edge": True}
    k = int(np.argmax(fs))
    a = float(fine[k])
    if 0 < k < len(fs) - 1:  # the peak of the parabola through the best fine score and its neighbours
        den = fs[k - 1] - 2 * fs[k] + fs[k + 1]
        if den < 0:
            a += float(np.clip(0.5 * (fs[k - 1] - fs[k + 1]) / den, -0.5, 0.5)) * math.radians(0.2)
    return a, figures


class ShadedTemplates:
    """The part's mesh rendered shaded from a camera (a private PyBullet client, TinyRenderer, nothing else in
    the scene): the templates of the intensity match. ``rgba``: the part's paint (the cell's default)."""

    def __init__(self, rgba=(0.8, 0.5, 0.2, 1.0)):
        self.rgba = [float(v) for v in rgba]
        self._client = None
        self._body, self._key = None, None

    def render(self, verts, faces, T_part, K, T_cam, roi) -> tuple[np.ndarray, np.ndarray]:
        """(gray (h, w) float32, mask (h, w) bool) of the part at T_part (4, 4) seen by the camera (K, T_cam
        world_T_optical) in the window ``roi`` (u0, v0, u1, v1) of its image."""
        import pybullet as p
        from pybullet_utils import bullet_client

        from sim.cameras import CameraModel, view_matrix

        if self._client is None:
            self._client = bullet_client.BulletClient(p.DIRECT)
        c = self._client
        key = _key(verts, faces, np.zeros(3))
        if key != self._key:
            if self._body is not None:
                c.removeBody(self._body)
            import os
            import tempfile

            import trimesh

            # from an OBJ file, with its vertex normals (a mesh given by vertices and indices renders unlit)
            fd, path = tempfile.mkstemp(suffix=".obj")
            os.close(fd)
            try:
                trimesh.Trimesh(np.asarray(verts, float), np.asarray(faces, int), process=False).export(path)
                vis = c.createVisualShape(p.GEOM_MESH, fileName=path, rgbaColor=self.rgba)
            finally:
                os.unlink(path)
            self._body, self._key = c.createMultiBody(0, -1, vis, [0, 0, 0]), key
        from scipy.spatial.transform import Rotation

        c.resetBasePositionAndOrientation(self._body, np.asarray(T_part)[:3, 3].tolist(),
                                          Rotation.from_matrix(np.asarray(T_part)[:3, :3]).as_quat().tolist())
        u0, v0, u1, v1 = roi
        cam = CameraModel(u1 - u0, v1 - v0, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) - u0,
                          float(K[1, 2]) - v0)
        w, h, rgba, _, seg = c.getCameraImage(cam.width, cam.height, view_matrix(T_cam), cam.projection_matrix(),
                                              renderer=p.ER_TINY_RENDERER)
        rgb = np.asarray(rgba, np.uint8).reshape(h, w, 4)[:, :, :3]
        gray = rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
        return gray, np.asarray(seg).reshape(h, w) == self._body

    def close(self) -> None:
        if self._client is not None:
            self._client.disconnect()
            self._client = None


def look(verts: np.ndarray, faces: np.ndarray, T_believed: np.ndarray, fold: int, camera, image, move_camera,
         toward_xy, shaded: ShadedTemplates | None = None, max_views: int = 3, search_deg: float = 20.0,
         position_only: bool = False) -> tuple[np.ndarray | None, dict]:
    """One hand-eye look at a presented part: the camera arm hovers over the believed pose and looks down
    at it, and :func:`refine` matches the part's mesh to the image. Returns (T (4, 4) | None, info).

    camera() -> (K (3, 3), T_cam (4, 4) world_T_optical now); image() -> (h, w, 3) uint8 RGB taken after
    the arm came to rest (None: no frame); move_camera(T_cam_wanted, T_cam_now) -> bool, the camera arm
    moved so its camera is at T_cam_wanted (reached); ``toward_xy`` (2,): the camera arm's base, the side
    it looks from first (:func:`view_poses`). With ``shaded``, a part whose turn neither its silhouette nor its
    shading shows from there is looked at from the sides around it where a turn changes its shaded render
    most (:func:`distinguishability`), up to ``max_views`` views in all. None with info['why'] when no view is
    reachable, no frame came or no view settles the azimuth. ``search_deg``: the turns searched either side of
    the believed azimuth (180: a part presented at any azimuth; then the shifts searched reach 35 % of the
    part's size, the believed box centre being that of the wrong turn). ``position_only``: see :func:`refine`."""
    K, T_now = camera()
    c = part_centre(verts, T_believed)
    size = float(np.linalg.norm(np.ptp(np.asarray(verts, float), axis=0)))
    h_img = int(round(2 * K[1, 2]))
    views = iter(view_poses(c, size, toward_xy, float(K[0, 0]), h_img))
    tried: list[dict] = []
    T, info = None, {"why": "the camera arm reaches no view of the part"}
    while len(tried) < max_views:
        T_cam = None
        for T_view in views:  # the next one the arm reaches
            reached = move_camera(T_view, T_now)
            K, T_now = camera()
            if reached and np.linalg.norm(T_now[:3, 3] - T_view[:3, 3]) < 0.01:
                T_cam = T_now
                break
        if T_cam is None:
            break
        rgb = image()
        if rgb is None:
            info = {"why": "no hand-eye frame came"}
            break
        T, info = refine(rgb, K, T_cam, verts, faces, T_believed, fold=fold, shaded=shaded, search_deg=search_deg,
                         search_mm=6.0 if search_deg <= 20.0 else max(6.0, 350.0 * size), position_only=position_only)
        info["distance_m"] = round(float(np.linalg.norm(T_cam[:3, 3] - c)), 3)
        tried.append({"eye": [round(float(v), 3) for v in T_cam[:3, 3]], **{k: info[k] for k in ("why",)
                                                                             if k in info}})
        if T is not None or shaded is None or "shows the turn" not in info.get("why", ""):
            break
        if len(tried) == 1:  # other sides, ranked by how much a turn would show there (renders only)
            others = view_poses(c, size, toward_xy, float(K[0, 0]), h_img, elevations=(55.0, 35.0, 20.0, 12.0),
                                sides=(45.0, -45.0, 90.0, -90.0, 135.0, -135.0, 180.0))
            views = iter(sorted(others, key=lambda V: -distinguishability(shaded, K, V, verts, faces, T_believed)))
    info["views"] = tried
    return T, info
