"""Belt-drive family of built-in products (WRS2018 belt drive unit, its variants and surprise swaps)."""
