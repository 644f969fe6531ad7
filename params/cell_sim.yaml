# cell_sim: the PyBullet cell simulator (sim/params.py documents every field).
cell_sim:
  ros__parameters:
    physics_hz: 240
    real_time: true
    camera_rate_hz: 10.0
    joint_state_rate_hz: 50.0
    wrench_rate_hz: 100.0
    part_pose_rate_hz: 10.0
    clock_rate_hz: 100.0
    gt_mask_every: 1
    render_workers: true
    renderer: egl
    robot_visual: light
    shadows: false
    camera_near: 0.02
    camera_far: 4.0
    hand_eye_width: 640
    hand_eye_height: 480
    hand_eye_fx: 615.0
    hand_eye_fy: 615.0
    hand_eye_cx: 320.0
    hand_eye_cy: 240.0
    hand_eye_offset: [0.065, 0.0, 0.02]
    overhead_width: 640
    overhead_height: 480
    overhead_fx: 554.0
    overhead_fy: 554.0
    overhead_cx: 320.0
    overhead_cy: 240.0
    overhead_eye: [0.5, 0.0, 1.3]
    overhead_target: [0.5, 0.0, 0.0]
    arm_spacing: 0.6
    arm_max_force: 87.0
    arm_max_speed: 1.0
    arm_home: [0.0, -0.5, 0.0, -2.2, 0.0, 1.7, 0.785]
    gripper_force: 40.0
    grasp_model: constraint
    finger_friction: 1.2
    finger_spinning_friction: 0.01
    stage_xy: [0.55, -0.3]
    stage_radius: 0.1
    stage_height: 0.06
    stage_max_speed: 1.0
    jig_xy: [0.55, 0.0]
    jig_radius: 0.08
    jig_height: 0.06
    jig_fixed: true
    jig_mass: 1.2
    jig_table_friction: 0.5
    jig_bed_stiffness: 250.0
    jig_bed_damping: 5.0
    jig_friction: 1.0
    jig_vacuum_pressure: 90000.0
    jig_hold_efficiency: 0.2
    jig_conform_depth: 0.006
    jig_filter_steps: 12
    tray_xy: [0.4, 0.4]
    tray_rows: 2
    tray_cols: 3
    tray_pitch: 0.09
    part_density: 1200.0
    part_friction: 0.8
    seed: 0
