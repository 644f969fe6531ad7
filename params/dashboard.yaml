# dashboard: the cell's live web view (arcell/dashboard/params.py documents every field).
dashboard:
  ros__parameters:
    host: 127.0.0.1
    port: 8765
    token: ""
    cameras: [overhead, hand_eye]
    image_rate_hz: 4.0
    image_width: 320
    jpeg_quality: 70
    detection_max_age_s: 2.0
    nodes: [cell_sim, annotator, recorder, detector, sequence_planner, jig_planner]
    diagnostics_stale_s: 5.0
    service_timeout_s: 120.0
    products: ""
    retry_bind_s: 5.0
