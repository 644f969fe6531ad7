"""Perception: ArUco marker annotation, masking, coverage and domain adaptation (dissertation ch. 2)."""
