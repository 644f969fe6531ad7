sequence_planner:
  ros__parameters:
    product: belt_drive
    generations: 100
    iterations: 10
    pop_size: 0
    init: rearrange
    objective: nsga2
    seed: 0
    engine: fast
    replan_generations: 20
    replan_iterations: 3
    plan_on_start: true
    watch_period_s: 2.0
    plan_cache_dir: runs/plan_cache
