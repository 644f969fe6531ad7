"""Thin rclpy node adapters over the ROS-free cores, one node per module."""
