# arcell supervisor (`arcell up`): which nodes, in which order, how to tell each is ready, restart policy.
# ROS 2 params form. Top-level keys are defaults for every node; node.<name>.<key> overrides one
# (keys: topics, services, ping, log_pattern, settle_s, module, params_file, ros_args,
#  ready_timeout_s, grace_s, max_restarts, backoff_initial_s, backoff_factor, backoff_max_s,
#  stable_after_s, start_retries, liveness_timeout_s, spare). Readiness = every listed topic/service is in the ROS graph for that
# node and (ping) the node answers its ~/list_parameters service. Shutdown runs in reverse order.
supervisor:
  ros__parameters:
    nodes: [cell_sim, annotator, recorder, detector, sequence_planner, jig_planner, dashboard]
    ready_timeout_s: 60.0
    grace_s: 5.0
    max_restarts: 3
    backoff_initial_s: 0.5
    backoff_factor: 2.0
    backoff_max_s: 10.0
    stable_after_s: 30.0
    start_retries: 0
    ping: true
    # kill + restart a ready node that answers no ping (~/list_parameters, once a second) this long: hung.
    # Per node below: cell_sim, detector and jig_planner run long callbacks on one executor thread.
    liveness_timeout_s: 15.0
    # once the graph is up, each node keeps a spare process waiting (Python started, its module imported,
    # no DDS participant): a restart hands it the go instead of starting Python and importing again
    spare: true
    poll_period_s: 0.05
    chaos_targets: [detector, sequence_planner]
    chaos_first_after_s: 5.0
    chaos_interval_s: 5.0
    node:
      cell_sim:
        ready_timeout_s: 120.0
        liveness_timeout_s: 60.0
        topics:
          - /cell/joint_states
          - /cell/hand_eye/image_raw
          - /cell/overhead/image_raw
        services:
          - /cell/jig/vacuum
          - /cell/left_gripper/close
          - /cell/right_gripper/close
      recorder:
        services: [/recorder/start, /recorder/stop]
      detector:
        liveness_timeout_s: 30.0
      sequence_planner:
        liveness_timeout_s: 10.0  # plans in a worker thread: its executor always answers
      jig_planner:
        liveness_timeout_s: 60.0
        topics: [/planning/fixing_plan]
        services: [/jig_planner/plan]
      dashboard:
        topics: [/cell/steps, /planning/assembly_plan]
