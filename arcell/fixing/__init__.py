"""Parts-fixing on the soft jig: which part lies on the jig in which posture (dissertation ch. 4)."""
