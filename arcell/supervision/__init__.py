"""Supervision: starting, watching and restarting the cell's node processes (ROS-free core)."""
