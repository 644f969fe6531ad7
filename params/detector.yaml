detector:
  ros__parameters:
    camera: overhead
    checkpoint: runs/detector.pt   # from `arcell train`; reloaded when the parameter or the file changes
    expected_classes: ""           # e.g. "PB-A,PB-B,P-A,P-B,C-A,C-B": refuse checkpoints for other classes
    score_threshold: 0.5           # Table 2.3 / 2.10 use confidence 0.5
    device: cpu                    # cpu | cuda | auto
    threads: 1
    min_image_size: 32
    max_rate_hz: 0.0               # 0: every frame
    watch_period_s: 2.0
    marker_frame: world            # table positions are in the table frame (= world z = 0 in the cell)
    publish_markers: true
