# arcell whole-cell scenario (`arcell up --scenario NAME`): not a node, but the same ROS 2 params form.
scenario:
  ros__parameters:
    camera_rate_hz: 0.5        # cell camera rate while assembling (the bag records the overhead camera)
    real_time: false           # physics flat out; every camera tick still rendered
    clock_rate_hz: 25.0        # /clock per sim second (100 flat out floods every client)
    plan_timeout_s: 180.0
    detector_budget_s: 240.0   # tray detector training budget when none is cached for the product
    detector_cache: ~/.cache/arcell/detectors  # once per machine: shared by every checkout and run
    detector_nice: 5           # the training process yields the CPU to collection and planning
    use_detector: true         # the executor picks from the detector node's detections (false: the presented pose, a labelled shortcut)
    detector_training: collection  # collection: the collect phase's set adapted to the tray scene; simulator: renders + sim labels
    detector_adapt: BS         # Original | BS | Mixed (arcell.learning.tray_adapt)
    detect_score: 0.3          # a first look accepts detections from this score
    second_look_score: 0.15    # the second look (another view) from this one
    tray_layout: pockets       # pockets: each part in a tray slot's holder; random: anywhere in the tray, any azimuth
    detection_wait_s: 90.0     # longest hold of a pick for the detector node's detections (a node that is down)
    chaos_first_after_s: 3.0
    chaos_interval_s: 8.0
    surprise_learn: true       # the surprise part: collected on the stage, the tray detector fine-tuned for it
    surprise_budget_s: 90.0    # the fine-tune's wall budget (in a child process; the new part's pick waits for it)
    surprise_max_frames: 24    # frames of the surprise part's collection at most (stops at full coverage)
    surprise_precision: auto   # auto: bf16 where native (AMX / AVX512-BF16), else fp32; or fp32 / bf16
    surprise_new_share: 0.5    # share of the fine-tune's pasted parts that are the new part
    surprise_reuse: false      # true: a cached collection / fine-tune of the surprise part is reused
    collect: true              # short collection of the product's distinct parts on the rotating stage (radar charts)
    collect_max_parts: 40      # distinct parts collected (identical meshes once): all of belt_drive's 25
    collect_budget_s: 180.0    # no further part is started after this many seconds
    collect_cache: ~/.cache/arcell/collections
    idle_cell: true            # the cell at wall-clock pace, cameras off, while the scenario does not use it
    insertion: join            # join (default, every step scripted) | skill: the physics path (`arcell up --physics`)
    record_topics:
      - /clock
      - /cell/joint_states
      - /cell/part_ids
      - /cell/ground_truth/part_poses
      - /cell/overhead/image_raw
      - /cell/overhead/camera_info
      - /planning/assembly_plan
      - /planning/fixing_plan
      - /perception/detections
      - /diagnostics
      - /collection/image_raw        # the surprise part's collection on the rotating stage
      - /collection/camera_info
      - /collection/annotations
      - /recording/progress
