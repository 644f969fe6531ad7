annotator:
  ros__parameters:
    camera: overhead
    method: multi            # multi (all visible markers, background mask) | single (one marker, noise mask)
    mask_mode: background    # falls back to the surrounding colour until a background image is set
    background_path: ""
    objects_file: ""         # "" = params/objects.yaml
    product: ""              # e.g. belt_drive: also annotate that product's parts
    # camera optical frame in the table frame (row-major 4x4): here the cell's overhead camera
    # (sim/params.py: eye 0.5 0 1.3 looking down, table = world z = 0). All zeros = unknown (azimuth
    # relative to the camera, no table position). A moving camera (hand_eye) publishes ~/camera_in_table.
    camera_in_table: [0.0, -1.0, 0.0, 0.5, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 1.3, 0.0, 0.0, 0.0, 1.0]
    min_markers: 1
    max_reprojection_px: 3.0
    mask_margin_px: 3.0
    object_margin_px: 3
    bbox_margin_px: 6.0
    adaptive_window_min: 7
    adaptive_window_max: 17
    adaptive_window_step: 10
    corner_refinement: subpix
    seed: 0
    publish_masked: true
