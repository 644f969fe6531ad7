jig_planner:
  ros__parameters:
    product: ""
    natural_up: "+z"
    follow_plan_directions: true
    cog_tolerance: 1.0e-6
    keep_posture: false
