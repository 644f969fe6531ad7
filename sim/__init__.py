"""PyBullet simulation of the cell: dual-arm robot, rotating stage, vacuum soft jig, cameras, parts."""
