"""The product data model shared by planning, fixing, perception and the cell.

Units inside the code are metres and kilograms. A part's mesh is in its own
local frame; ``pose`` places it in the product frame at its assembled position.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

DEFORMABLE_KINDS = ("rigid", "ring", "string")
FIT_KINDS = ("press", "thread", "snap")
"""Interference fits (an overlap in the assembled pose that is meant): a thin shell around a common axis."""


@dataclass
class Part:
    """One part.

    id : unique, stable identifier (used in sequences and messages)
    mesh : trimesh.Trimesh in the part's local frame, metres
    pose : (4, 4) float, assembled pose in the product frame, metres
    deformable : 'rigid', 'ring' (belt, O-ring, chain) or 'string' (wire, cable)
    density : kg/m^3 (used when mass is None)
    mass : kg, overrides density
    """

    id: str
    name: str
    mesh: trimesh.Trimesh
    pose: np.ndarray
    deformable: str = "rigid"
    density: float | None = 2700.0
    mass: float | None = None
    mesh_file: str | None = None

    def mesh_in_product(self) -> trimesh.Trimesh:
        """The mesh moved to its assembled pose (a copy)."""
        m = self.mesh.copy()
        m.apply_transform(self.pose)
        return m

    @property
    def resolved_mass(self) -> float:
        if self.mass is not None:
            return float(self.mass)
        return float(abs(self.mesh.volume) * (self.density or 0.0))


@dataclass
class Product:
    """A product: parts in their assembled poses, plus the generator's ground truth when known.

    truth['insertions'] : list of (male_id, female_id) pairs for built-in products.
    fits : declared interference fits, [{"parts": (a, b), "kind": one of FIT_KINDS, "axis": 'x'|'y'|'z'|None}]
    repairs : part id -> what repair on load changed (arcell.products.repair.RepairReport)
    """

    name: str
    parts: list[Part]
    truth: dict = field(default_factory=dict)
    source: Path | None = None
    fits: list[dict] = field(default_factory=list)
    repairs: dict = field(default_factory=dict)

    @property
    def ids(self) -> list[str]:
        return [p.id for p in self.parts]

    def part(self, part_id: str) -> Part:
        for p in self.parts:
            if p.id == part_id:
                return p
        raise KeyError(f"product {self.name!r} has no part {part_id!r}")


@dataclass(frozen=True)
class BuiltinSpec:
    """A built-in product: its name, a one-line description and a zero-argument generator."""

    name: str
    description: str
    make: Callable[[], Product]


class Catalogue(dict):
    """name -> :class:`BuiltinSpec` of one generator module, in registration order.

    Generator modules fill their own catalogue; ``arcell.products.registry`` imports them and
    merges the catalogues, so no generator module needs the registry (no import cycle).
    """

    def register(self, name: str, description: str):
        """Decorator adding a zero-argument generator under ``name``."""
        def deco(fn: Callable[[], Product]) -> Callable[[], Product]:
            if name in self:
                raise ValueError(f"built-in product {name!r} registered twice")
            self[name] = BuiltinSpec(name, description, fn)
            return fn
        return deco


def copy_product(p: Product) -> Product:
    """A deep copy of a product (meshes, poses and truth), safe to change."""
    parts = [
        Part(id=q.id, name=q.name, mesh=q.mesh.copy(), pose=q.pose.copy(), deformable=q.deformable,
             density=q.density, mass=q.mass, mesh_file=q.mesh_file)
        for q in p.parts
    ]
    return Product(name=p.name, parts=parts, truth=copy.deepcopy(p.truth), source=p.source,
                   fits=copy.deepcopy(p.fits), repairs=dict(p.repairs))
