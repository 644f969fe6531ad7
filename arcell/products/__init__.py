"""Products: the product format and the built-in parametric products.

``load_product(name_or_path)`` gives a :class:`Product` from a built-in name, a product folder
or an assembled scene file; ``save_product(product, folder)`` writes a product folder;
``list_products()`` names the built-ins. Bad input raises :class:`ProductError`.
"""

from arcell.products.format import ProductError, load_product, load_scene, save_product, save_scene
from arcell.products.model import DEFORMABLE_KINDS, Part, Product
from arcell.products.registry import list_products

__all__ = ["DEFORMABLE_KINDS", "Part", "Product", "ProductError", "list_products", "load_product",
           "load_scene", "save_product", "save_scene"]
