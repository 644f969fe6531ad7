"""The cell's scene kept in a file, so that a restarted simulator comes back with it (as a real cell's parts
stay where they were while its controller restarts).

What is kept (schema ``arcell.cell_state/1``, one JSON file, replaced atomically: written beside it,
then renamed): every part (its mesh, in a content-named ``.npz`` beside the file and written once, its
pose, mass, fixed flag, colour, texture), the parts anchored to the world, the jig's vacuum and the parts
it holds, the assembly's members, fasteners (part -> the part it is fixed to) and tray holders, a sliding
jig's pose (``jig_fixed: false``), the
stage's angle and target, each arm's 9 joint positions and its gripper, and the sim clock.

What is not: velocities (restored at zero), a running trajectory (the arm holds where it was), a
probe push, contact watches and a grasp in progress: the restored gripper is open and the part is not
attached (a constraint grasp re-created by the simulator would be the simulator's work); the restore
report names each. The assembly's hand pass-through filters (set_arm_contact, settle_grip) belong to a
step in progress and are not kept either.

:class:`SceneStateFile` saves on every change of the scene's structure (the first tick after it) and
the poses at ``rate_hz``; :func:`restore` rebuilds a freshly built Cell from the file. ROS-free.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from arcell.cache import mesh_content_key
from sim.cell import Cell
from sim.names import ARMS

log = logging.getLogger(__name__)

SCHEMA = "arcell.cell_state/1"


@dataclass
class RestoreReport:
    """What :func:`restore` did. ``parts``: restored ids; ``failed``: id -> why not; ``dropped``: what a
    restart loses ("left arm: grasp of pin", "right arm: trajectory"); ``age_s``: wall seconds between the
    last save and the restore."""

    path: str
    parts: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    dropped: list[str] = field(default_factory=list)
    held: list[str] = field(default_factory=list)
    fastened: list[str] = field(default_factory=list)
    sim_time_s: float = 0.0
    age_s: float | None = None
    restore_s: float = 0.0
    error: str = ""  # the file could not be used at all (the cell starts empty)

    def summary(self) -> str:
        if self.error:
            return f"scene state {self.path} not restored: {self.error}"
        out = (f"scene restored from {self.path} (saved {self.age_s:.1f} s before; sim time {self.sim_time_s:.2f} s): "
               f"{len(self.parts)} part(s) {self.parts}, jig holding {self.held}, fastened {self.fastened}")
        if self.failed:
            out += f"; NOT restored: {self.failed}"
        if self.dropped:
            out += f"; dropped by the restart: {self.dropped}"
        return out


def _atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a reader (or a process killed mid-write) sees the old file or the
    new one, never a part: write beside it, then rename (POSIX rename is atomic on one file system)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def mesh_dir(state_path: Path) -> Path:
    return state_path.with_name(state_path.name + ".meshes")


class SceneStateFile:
    """Keeps one Cell's scene in ``path`` (see the module doc). Not thread-safe: call from the stepping thread."""

    def __init__(self, path: str | Path, rate_hz: float = 5.0):
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.path = Path(path).expanduser()
        self.period_s = 1.0 / float(rate_hz)
        self._meshes: dict[tuple[str, int], str] = {}  # (part id, body id) -> mesh file name
        self._signature: tuple | None = None
        self._last = -math.inf
        self.saves = 0
        self.structure_saves = 0
        self.last_save_s = 0.0  # wall seconds the last save took
        self.max_save_s = 0.0
        self.last_bytes = 0
        self.errors = 0
        self.last_error = ""

    # ------------------------------------------------------------------ saving
    def tick(self, cell: Cell, assembly, now: float | None = None) -> bool:
        """Save if the scene's structure changed since the last save or ``1 / rate_hz`` has passed; True if
        saved. An error (disk full, a part removed under it) is counted and logged, never raised."""
        now = time.monotonic() if now is None else now
        sig = signature(cell, assembly)
        changed = sig != self._signature
        if not changed and now - self._last < self.period_s:
            return False
        try:
            self.save(cell, assembly)
        except Exception as exc:  # noqa: BLE001 - keeping the state must never stop the simulator
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            if self.errors == 1 or self.errors % 100 == 0:
                log.warning("scene state not saved to %s (%d time(s)): %s", self.path, self.errors, self.last_error)
            self._last = now  # retried a period later, not every tick
            return False
        self._signature = sig
        self._last = now
        self.structure_saves += int(changed)
        return True

    def save(self, cell: Cell, assembly) -> None:
        t0 = time.perf_counter()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        state = capture(cell, assembly, self._mesh_file)
        data = json.dumps(state, separators=(",", ":")).encode()
        _atomic_write(self.path, data)
        self.saves += 1
        self.last_bytes = len(data)
        self.last_save_s = time.perf_counter() - t0
        self.max_save_s = max(self.max_save_s, self.last_save_s)

    def _mesh_file(self, cell: Cell, pid: str) -> str:
        key = (pid, cell.body_id(pid))
        name = self._meshes.get(key)
        if name is None:
            spec = cell.part_specs()[pid]
            v = np.ascontiguousarray(spec["vertices"], dtype=np.float64)
            f = np.ascontiguousarray(spec["faces"], dtype=np.int64)
            name = f"{mesh_content_key(trimesh.Trimesh(vertices=v, faces=f, process=False))}.npz"
            folder = mesh_dir(self.path)
            if not (folder / name).exists():
                folder.mkdir(parents=True, exist_ok=True)
                tmp = folder / f".{name}.{os.getpid()}.tmp.npz"
                np.savez(tmp, vertices=v, faces=f)
                os.replace(tmp, folder / name)
            self._meshes = {k: n for k, n in self._meshes.items() if k[0] in cell.part_ids()}
            self._meshes[key] = name
        return name

    # ------------------------------------------------------------------ loading
    def load(self) -> dict | None:
        """The saved state, None if there is no file; ValueError if it is not a readable state."""
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise ValueError(f"cannot read {self.path}: {exc}") from exc
        try:
            state = json.loads(text)
        except ValueError as exc:
            raise ValueError(f"{self.path} is not JSON: {exc}") from exc
        if not isinstance(state, dict) or state.get("schema") != SCHEMA:
            got = state.get("schema") if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"{self.path} is not an {SCHEMA} file (schema {got!r})")
        return state

    def restore(self, cell: Cell, commands) -> RestoreReport | None:
        """Restore the saved scene into ``cell`` (just built, empty) and ``commands`` (its CommandServer);
        None if there is no file. A bad file gives a report with ``error`` and an untouched cell."""
        try:
            state = self.load()
        except ValueError as exc:
            return RestoreReport(str(self.path), error=str(exc))
        if state is None:
            return None
        try:
            return restore(cell, commands, state, mesh_dir(self.path), str(self.path))
        except Exception as exc:  # noqa: BLE001 - a state half restored is worse than none: start empty
            cell.reset()
            commands.reset()
            return RestoreReport(str(self.path), error=f"restore failed ({type(exc).__name__}: {exc}); the cell starts empty")


def signature(cell: Cell, assembly) -> tuple:
    """The scene's structure (what is in it and what holds what), without poses: a save is due when it changes."""
    return (tuple(cell.part_ids()), cell.vacuum, tuple(cell.held_parts()), tuple(cell.anchored_parts()),
            tuple(assembly.members), tuple(sorted(assembly.fasteners)), tuple(sorted(assembly.holders)),
            tuple(cell.gripper_closed(a) for a in ARMS), tuple(cell.trajectory_active(a) for a in ARMS),
            cell.stage_target)


def _fastened_to(cell: Cell, assembly) -> dict[str, str]:
    """Fastened part -> the part its constraint fixes it to (read from the constraint itself)."""
    by_body = {cell.body_id(pid): pid for pid in cell.part_ids()}
    out = {}
    for pid, cid in assembly.fasteners.items():
        info = cell.client.getConstraintInfo(cid)
        parent, child = by_body.get(info[0]), by_body.get(info[2])
        other = parent if child == pid else child
        if other is not None:
            out[pid] = other
    return out


def capture(cell: Cell, assembly, mesh_file) -> dict:
    """The scene as an ``arcell.cell_state/1`` dict; ``mesh_file(cell, part id)`` names each part's mesh file."""
    parts = []
    specs = cell.part_specs()
    for pid in cell.part_ids():
        spec = specs[pid]
        entry = {"id": pid, "mesh": mesh_file(cell, pid), "pose": np.round(cell.part_pose(pid), 9).tolist(),
                 "mass": cell.part_mass(pid), "fixed": bool(spec["fixed"]), "rgba": list(spec["rgba"]),
                 "texture": spec.get("texture")}
        if spec.get("texture"):  # a textured OBJ keeps its UVs only from its own file
            entry["visual_file"], entry["visual_scale"] = spec["visual_file"], spec["visual_scale"]
        parts.append(entry)
    arms = {}
    for arm in ARMS:
        a = cell.arms[arm]
        q = [s[0] for s in cell.client.getJointStates(a.body, a.joints + a.fingers)]
        arms[arm] = {"q": q, "gripper_closed": cell.gripper_closed(arm), "grasped": cell.grasped_part(arm),
                     "trajectory": cell.trajectory_active(arm)}
    return {"schema": SCHEMA, "saved_wall": time.time(), "steps": cell.steps, "sim_time_s": cell.time_s,
            "parts": parts, "anchored": cell.anchored_parts(),
            "jig": {"vacuum": cell.vacuum, "held": cell.held_parts(),
                    "base": [list(v) for v in cell.client.getBasePositionAndOrientation(cell.jig)]},
            "assembly": {"members": list(assembly.members), "fasteners": _fastened_to(cell, assembly),
                         "holders": sorted(assembly.holders)},
            "stage": {"angle": cell.stage_angle(), "target": cell.stage_target},
            "arms": arms}


def restore(cell: Cell, commands, state: dict, meshes: Path, path: str = "") -> RestoreReport:
    """Rebuild ``state`` in ``cell`` (just built, empty) and ``commands.assembly``. A part that cannot be
    rebuilt (its mesh file gone) is skipped, with the reason in the report, and so is everything that
    refers to it."""
    t0 = time.perf_counter()
    rep = RestoreReport(path, sim_time_s=float(state.get("sim_time_s", 0.0)))
    saved = state.get("saved_wall")
    rep.age_s = round(time.time() - saved, 3) if isinstance(saved, (int, float)) else None
    cell.resume_at(int(state.get("steps", 0)))
    for entry in state.get("parts", []):
        pid = entry.get("id")
        try:
            _spawn(cell, entry, meshes)
            rep.parts.append(pid)
        except Exception as exc:  # noqa: BLE001 - one bad part must not lose the others
            rep.failed[str(pid)] = f"{type(exc).__name__}: {exc}"
    have = set(cell.part_ids())
    for pid in state.get("anchored", []):
        if pid in have:
            cell.anchor_part(pid)
    # the arms where they were, holding still; a grasp is not re-made (see the module doc)
    for arm, s in (state.get("arms") or {}).items():
        if arm not in cell.arms:
            continue
        q = np.asarray(s.get("q", []), dtype=np.float64)
        a = cell.arms[arm]
        if q.shape == (9,) and np.all(np.isfinite(q)):
            cell.set_arm_positions(arm, np.clip(q[:7], a.lower, a.upper))  # a motor's overshoot past a limit
            for j, v in zip(a.fingers, q[7:]):
                cell.client.resetJointState(a.body, j, float(v), 0.0)
        grasped = s.get("grasped")
        if grasped:
            rep.dropped.append(f"{arm} arm: grasp of {grasped} (gripper open, the part where it was)")
        elif s.get("gripper_closed"):
            cell.set_gripper(arm, True)
        if s.get("trajectory"):
            rep.dropped.append(f"{arm} arm: trajectory (the arm holds where it was)")
    stage = state.get("stage") or {}
    cell.client.resetJointState(cell.stage, 0, float(stage.get("angle", 0.0)), 0.0)
    cell.set_stage_angle(float(stage.get("target", 0.0)))
    asm = commands.assembly
    a_state = state.get("assembly") or {}
    for pid in a_state.get("holders", []):
        if pid in have:
            asm.hold_in_tray(pid)
    for pid in a_state.get("members", []):
        if pid in have:
            asm.join(pid)
    for pid, to in (a_state.get("fasteners") or {}).items():
        if pid in have and to in have:
            asm.fasten(pid, to)
            rep.fastened.append(pid)
    jig = state.get("jig") or {}
    if not cell.params.jig_fixed and jig.get("base"):  # a sliding jig (the force plate of Fig 4.7) stays where it slid
        pos, quat = jig["base"]
        cell.client.resetBasePositionAndOrientation(cell.jig, pos, quat)
    if jig.get("vacuum"):
        rep.held = [pid for pid in jig.get("held", []) if pid in have]
        cell.restore_vacuum(rep.held)
    rep.restore_s = round(time.perf_counter() - t0, 4)
    return rep


def _spawn(cell: Cell, entry: dict, meshes: Path) -> None:
    pid = entry["id"]
    texture = entry.get("texture")
    common = {"mass": float(entry["mass"]), "fixed": bool(entry.get("fixed", False)), "rgba": entry.get("rgba")}
    visual = entry.get("visual_file")
    if texture and visual and Path(visual).is_file():  # the textured OBJ itself (its UVs)
        cell.spawn_part(pid, visual, entry["pose"], texture=texture, scale=float(entry.get("visual_scale", 1.0)),
                        **common)
        return
    with np.load(meshes / entry["mesh"]) as npz:
        mesh = trimesh.Trimesh(npz["vertices"], npz["faces"], process=False)
    cell.spawn_part(pid, mesh, entry["pose"], texture=texture, **common)
