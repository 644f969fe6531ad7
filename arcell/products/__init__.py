"""Products: the product format and the built-in parametric products."""
