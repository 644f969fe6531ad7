"""The scenario's collection phase: a short closed-loop session of the product's parts on the rotating stage.

ROS-free. :func:`collect_product` collects the product's distinct parts (parts with identical
meshes are collected once; at most ``max_parts``; no part is started after ``budget_s``) with the
closed-loop collector (arcell.perception.collection: render workers, marker annotator, A.2
novelty, next-best view over (viewpoint, azimuth sector) bins), writes the kept frames as a COCO
dataset and the coverage radar charts (Fig 2.7 style: one chart per part and viewpoint over the
azimuth sectors) into a cache folder keyed by the product's content and the session settings
(``<cache>/<product>_<hash>/``), and returns a summary (per part: frames, kept, coverage).

When that folder exists already, the summary is read from it instead of collecting, so repeated
runs of a product are fast. The charts are copied into ``out_dir`` (the run folder) either way.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import shutil
import time
from pathlib import Path

import numpy as np

from arcell.cache import mesh_content_key
from arcell.products.format import file_stem

log = logging.getLogger(__name__)

FORMAT = "arcell.collection_cache/1"
CHART_PARTS = 8  # parts (columns) per radar chart image


def short_params():
    """The short session's collector settings: 2 viewpoints x 8 azimuth sectors, 1 kept frame each; rendering
    in this process (starting render workers costs more than they save in a session this short)."""
    from arcell.perception.collection import CollectionParams

    return CollectionParams(elevations_deg=(30.0, 60.0), orientations=24, azimuth_bins=8, per_bin=1,
                            max_misses=8, workers=0, plan="closed")


mesh_key = mesh_content_key


def distinct_parts(product) -> tuple[list[str], dict[str, list[str]]]:
    """(ids of the first part of each mesh, in product order; first id -> ids of the same mesh)."""
    first: dict[str, str] = {}
    same: dict[str, list[str]] = {}
    for p in product.parts:
        k = mesh_key(p.mesh)
        pid = first.setdefault(k, p.id)
        same.setdefault(pid, []).append(p.id)
    return list(same), same


def cache_key(product, part_ids, params, max_frames: int, cell_params=None) -> str:
    """Hash of the collected parts' meshes, the collector's settings and the cell's parameters."""
    h = hashlib.sha1(FORMAT.encode())
    for pid in part_ids:
        h.update(pid.encode() + mesh_key(product.part(pid).mesh).encode())
    h.update(json.dumps(dataclasses.asdict(params), sort_keys=True, default=str).encode())
    h.update(str(int(max_frames)).encode())
    if cell_params is not None:
        h.update(json.dumps(dataclasses.asdict(cell_params), sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def radar_charts(folder: Path, parts: list[dict], elevations, bins: int, per_bin: int) -> list[str]:
    """coverage_<k>.png in ``folder``: rows = viewpoints, columns = up to CHART_PARTS parts; file names."""
    from arcell.perception.coverage import radar_grid_png

    names = []
    with_hist = [p for p in parts if p.get("histogram")]
    for k in range(0, len(with_hist), CHART_PARTS):
        chunk = with_hist[k:k + CHART_PARTS]
        counts = np.zeros((len(elevations) * len(chunk), bins), int)
        titles = []
        for v, el in enumerate(elevations):
            for j, p in enumerate(chunk):
                counts[v * len(chunk) + j] = np.asarray(p["histogram"], int)[v]
                titles.append(f"{p['part'][:14]} {el:.0f}°")
        mean = 100 * float(np.mean([p["coverage"] for p in chunk]))
        name = f"coverage_{k // CHART_PARTS + 1}.png"
        radar_grid_png(folder / name, counts, len(chunk), titles, per_bin,
                       f"stage collection coverage (viewpoint x azimuth sector): {mean:.0f} % of the bins")
        names.append(name)
    return names


def _chosen(product, max_parts: int, parts) -> tuple[list[str], list[str], dict[str, list[str]]]:
    """(the distinct parts collected, those over the cap, first id -> ids of the same mesh); ``parts``: only
    these part ids (a surprise part), else all of the product's."""
    firsts, same = distinct_parts(product)
    if parts is not None:
        unknown = sorted(set(parts) - set(product.ids))
        if unknown:
            raise ValueError(f"{product.name} has no part(s) {unknown}")
        firsts = [f for f in firsts if set(same[f]) & set(parts)]
        same = {f: same[f] for f in firsts}
    return firsts[:max_parts], firsts[max_parts:], same


def dataset_folder(product, cache_dir: str | Path, *, max_parts: int = 12, max_frames: int = 24, params=None,
                   cell_params=None, parts: list[str] | None = None) -> Path:
    """Where :func:`collect_product` keeps (or will keep) this session's COCO set, before it has run."""
    params = params or short_params()
    chosen = _chosen(product, max_parts, parts)[0]
    key = cache_key(product, chosen, params, max_frames, cell_params)
    return Path(cache_dir).expanduser() / f"{file_stem(product.name, keep='-_', limit=40)}_{key}"


def collect_product(product, cache_dir: str | Path, out_dir: str | Path | None = None, *, max_parts: int = 12,
                    budget_s: float = 90.0, max_frames: int = 24, params=None, cell_params=None, db=None,
                    progress=None, parts: list[str] | None = None, on_frame=None, reuse: bool = True) -> dict:
    """Summary of a short collection of ``product``'s distinct parts, from the cache when it has one.

    product : arcell.products.model.Product or a built-in product name
    max_parts : distinct parts collected (product order); max_frames : frames rendered per part at most
    budget_s : wall seconds after which no further part is started (those are listed as skipped)
    out_dir : the charts are copied to ``out_dir/collection/``; the summary's ``charts`` are then
        relative to ``out_dir`` (else to the cache folder)
    progress : called with each part's dict as it is done, with ``k`` (parts done) and ``n`` (parts chosen)
    parts : collect only these part ids (the surprise part of a variant), else every distinct part
    on_frame : called with every rendered frame (arcell.perception.collection.CollectedFrame) as it comes
        (the scenario publishes them for the run's bag); not called for a cached session
    reuse : False: collect again even when the cache has this session (the folder is replaced)
    """
    t0 = time.monotonic()
    if isinstance(product, str):
        from arcell.products import load_product

        product = load_product(product)
    if max_parts < 1 or max_frames < 1 or budget_s <= 0:
        raise ValueError("max_parts, max_frames >= 1 and budget_s > 0 required")
    params = params or short_params()
    chosen, over_cap, same = _chosen(product, max_parts, parts)
    folder = dataset_folder(product, cache_dir, max_parts=max_parts, max_frames=max_frames, params=params,
                            cell_params=cell_params, parts=parts)
    summary = _load_cached(folder) if reuse else None
    if summary is not None:
        summary["cached"] = True
    else:
        summary = _collect(product, folder, chosen, over_cap, same, params, max_frames, budget_s, cell_params, db,
                           progress, on_frame)
        summary["cached"] = False
        _publish(folder, summary, replace=not reuse)
    summary["dataset"] = str(folder)
    summary["seconds"] = round(time.monotonic() - t0, 2)
    if out_dir is not None:
        dst = Path(out_dir) / "collection"
        dst.mkdir(parents=True, exist_ok=True)
        summary["charts"] = []
        for name in summary.get("chart_files", []):
            shutil.copyfile(folder / name, dst / name)
            summary["charts"].append(f"collection/{name}")
    else:
        summary["charts"] = [str(folder / n) for n in summary.get("chart_files", [])]
    return summary


def _load_cached(folder: Path) -> dict | None:
    f = folder / "collection.json"
    if not f.is_file():
        return None
    try:
        summary = json.loads(f.read_text())
        if summary.get("format") != FORMAT or not (folder / "annotations.json").is_file() \
                or not all((folder / n).is_file() for n in summary.get("chart_files", [])):
            raise ValueError("incomplete cache folder")
        if (summary.get("skipped") or {}).get("budget"):
            # a session the time budget cut short is kept for its run, not reused: the next run collects again
            raise ValueError(f"{len(summary['skipped']['budget'])} part(s) were left out for time")
        return summary
    except (OSError, ValueError) as exc:
        log.warning("cached collection %s unusable (%s); collecting again", folder, exc)
        return None


def _collect(product, folder: Path, chosen, over_cap, same, params, max_frames, budget_s, cell_params, db,
             progress, on_frame=None) -> dict:
    tmp = folder.with_name(f"{folder.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        return _collect_into(tmp, product, chosen, over_cap, same, params, max_frames, budget_s, cell_params, db,
                             progress, on_frame)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _collect_into(tmp: Path, product, chosen, over_cap, same, params, max_frames, budget_s, cell_params, db,
                  progress, on_frame=None) -> dict:
    from arcell.perception.adapted_sets import CollectionWriter
    from arcell.perception.collection import Collector, ObjectReport
    from arcell.perception.objects import load_db

    t0 = time.monotonic()
    db = (db if db is not None else load_db()).with_product(product)
    label = {pid: f"{product.name}/{pid}" for pid in chosen}
    writer = CollectionWriter(tmp, [label[p] for p in chosen])
    parts, budget_cut = [], []

    def add(frame):
        kept = writer.add(frame)
        if on_frame is not None:
            on_frame(frame)
        return kept

    with Collector(db, params, cell_params=cell_params) as col:
        t_start = time.monotonic() - t0
        for pid in chosen:
            if time.monotonic() - t0 > budget_s:
                budget_cut.append(pid)
                continue
            t1 = time.monotonic()
            try:
                rep = col.collect_object(label[pid], add, max_frames=max_frames)
            except (ValueError, KeyError) as exc:
                rep = ObjectReport(label[pid], stopped=f"failed: {exc}")
            d = {"part": pid, "label": label[pid], "same_mesh": same[pid], "frames": rep.frames,
                 "annotated": rep.annotated, "kept": rep.kept, "coverage": round(rep.coverage, 4),
                 "stopped": rep.stopped, "seconds": round(time.monotonic() - t1, 2), "histogram": rep.histogram}
            parts.append(d)
            if progress is not None:
                progress({**d, "k": len(parts) + len(budget_cut), "n": len(chosen)})
        counts = dict(col.counts)
    wall = time.monotonic() - t0
    frames = sum(p["frames"] for p in parts)
    summary = {"format": FORMAT, "product": product.name, "parts": parts,
               "skipped": {"budget": budget_cut, "over_cap": list(over_cap)},
               "duplicates": {pid: ids[1:] for pid, ids in same.items() if len(ids) > 1},
               "frames": frames, "images": int(writer.counts["images"]),
               "coverage": round(float(np.mean([p["coverage"] for p in parts])), 4) if parts else 0.0,
               "collect_s": round(wall, 2), "startup_s": round(t_start, 2),
               "images_per_s": round(frames / max(wall - t_start, 1e-9), 2), "counts": counts,
               "max_frames_per_part": max_frames, "budget_s": budget_s,
               "params": json.loads(json.dumps(dataclasses.asdict(params), default=str))}
    writer.close(collection={k: v for k, v in summary.items() if k != "parts"})
    summary["chart_files"] = radar_charts(tmp, parts, params.elevations_deg, params.azimuth_bins, params.per_bin)
    (tmp / "collection.json").write_text(json.dumps(summary, indent=1, default=str))
    return {**summary, "_tmp": str(tmp)}


def _publish(folder: Path, summary: dict, replace: bool = False) -> None:
    """Move the finished temporary folder into place (a concurrent run's complete copy wins, unless
    ``replace``: this session was collected again on purpose)."""
    tmp = Path(summary.pop("_tmp"))
    folder.parent.mkdir(parents=True, exist_ok=True)
    if folder.exists() and (replace or _load_cached(folder) is None):
        shutil.rmtree(folder, ignore_errors=True)  # a stale, incomplete folder
    try:
        tmp.rename(folder)
    except OSError:
        if _load_cached(folder) is None:
            raise
        shutil.rmtree(tmp, ignore_errors=True)
