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
    max_overlap_frac: 0.05
    max_fit_overlap_frac: 0.35
    max_repair_volume_pct: 1.0
    plan_on_start: true
    watch_period_s: 2.0
    cell_feasible: false
    plan_cache_dir: runs/plan_cache
