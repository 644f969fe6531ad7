"""arcell: ROS-free cores of the agile assembly cell (planning, fixing, perception, learning, recording, supervision)."""
