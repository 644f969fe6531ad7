"""Fixing: which part the soft jig holds, in which posture (dissertation ch. 4)."""
