"""The built-in products: every generator module's catalogue, merged in one place.

Generator modules (:mod:`arcell.products.builtin`, :mod:`arcell.products.belt`) only fill their
own :class:`~arcell.products.model.Catalogue`; this module imports them, so the imports run one
way (registry -> generators -> geometry, model) and none is hidden in a function.
"""

from __future__ import annotations

from functools import lru_cache

from arcell.products import belt, builtin
from arcell.products.model import BuiltinSpec, Product, copy_product

__all__ = ["builtin_product", "copy_product", "describe", "list_products"]

_REGISTRY: dict[str, BuiltinSpec] = {}
for _catalogue in (builtin.PRODUCTS, belt.PRODUCTS):
    for _name, _spec in _catalogue.items():
        if _name in _REGISTRY:
            raise ValueError(f"built-in product {_name!r} is defined by two generator modules")
        _REGISTRY[_name] = _spec


def list_products() -> list[str]:
    """Names of the built-in products, in registration order."""
    return list(_REGISTRY)


def describe(name: str) -> str:
    """One-line description of built-in product ``name`` (KeyError if there is none)."""
    return _REGISTRY[name].description


@lru_cache(maxsize=None)
def _generate(name: str) -> Product:
    return _REGISTRY[name].make()


def builtin_product(name: str) -> Product:
    """A fresh copy of built-in product ``name`` (generated once per process, then copied)."""
    if name not in _REGISTRY:
        raise KeyError(name)
    return copy_product(_generate(name))
