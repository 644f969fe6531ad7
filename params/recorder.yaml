recorder:
  ros__parameters:
    topics:
      - /cell/overhead/image_raw
      - /cell/overhead/camera_info
      - /cell/hand_eye/image_raw
      - /cell/hand_eye/camera_info
      - /cell/joint_states
      - /perception/annotations
      - /perception/masked_image
      - /cell/ground_truth/part_poses
      - /cell/part_ids
      - /clock
      - /diagnostics
      - /recording/progress
    output: ""
    storage: mcap
    compression: zstd
    resume: true
    state_file: ""
    flush_period_s: 1.0
    standby: true  # a hot standby recorder beside the writer (README: costs a process)
    standby_buffer_s: 3.0
    standby_buffer_mb: 64.0
    autostart: false
    discovery_period_s: 0.5
    diagnostics_period_s: 1.0
