"""Recording: rosbag2 writing and reading, COCO dataset export."""
