"""Planning: part relations from CAD and assembly-sequence optimisation (dissertation ch. 3)."""
