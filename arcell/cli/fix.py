"""`arcell fix PRODUCT [--sequence ID,ID,...] [--json FILE]`: which part the soft jig fixes, in which posture."""

from __future__ import annotations

import json
import sys
from pathlib import Path

HELP = "plan which part the soft jig fixes, in which posture (no ROS needed)"


def add_arguments(p) -> None:
    p.add_argument("product", help="built-in product name, product folder or scene file")
    p.add_argument("--sequence", help="assembly order as comma-separated part ids (default: plan it first)")
    p.add_argument("--json", type=Path, help="write the fixing plan (arcell.fixing_plan/1 data) to FILE")
    p.add_argument("--params", type=Path, help="jig_planner params file (default params/jig_planner.yaml)")
    p.add_argument("--pick", choices=("fewest-refix", "best"), default="fewest-refix",
                   help="without --sequence: the planned Pareto sequence needing the fewest jig re-fix / "
                        "new-base events (default), or the planner's best-sum sequence")


def run(args) -> int:
    from arcell import params as params_mod
    from arcell.fixing.planner import FixingError
    from arcell.fixing.service import (
        NODE_NAME,
        JigPlanner,
        JigPlannerParams,
        fixing_events,
        planned_assembly,
        rank_by_fixing,
        request_from_assembly_plan,
    )

    try:
        p = params_mod.load(JigPlannerParams, NODE_NAME, args.params)
    except (OSError, ValueError) as exc:
        print(f"arcell fix: bad params: {exc}", file=sys.stderr)
        return 2
    planner = JigPlanner(JigPlannerParams(natural_up=p.natural_up, follow_plan_directions=p.follow_plan_directions,
                                          cog_tolerance=p.cog_tolerance))
    try:
        product, _, _ = planner.product_data(args.product)
        if args.sequence is not None:
            seq = [s.strip() for s in args.sequence.split(",") if s.strip()]
            removal = None
            print(f"{args.product}: given sequence {', '.join(seq) or '(empty)'}")
        else:
            data = planned_assembly(product)
            chosen = data
            if args.pick == "fewest-refix" and data["pareto"]:
                ranked = rank_by_fixing(args.product, data["pareto"], planner)
                chosen = ranked[0][0]
                best_n = next((n for s, n in ranked
                               if s["order"] == data["order"] and s["directions"] == data["directions"]), None)
                print(f"{args.product}: {len(ranked)} Pareto sequences, jig events {ranked[0][1]} (fewest) .. "
                      f"{ranked[-1][1]}; the best-sum sequence: {best_n if best_n is not None else '?'}")
            req = request_from_assembly_plan({"product": args.product, "order": chosen["order"],
                                              "directions": chosen["directions"]})
            seq, removal = list(req.sequence), list(req.removal_directions)
            print(f"{args.product}: planned sequence {', '.join(seq)}")
        plan = planner.plan(args.product, seq, removal)
    except FixingError as exc:
        print(f"arcell fix: {exc}", file=sys.stderr)
        return 1
    print(f"  step 1: {plan.sequence[0]} (first part)")
    for s in plan.steps:
        if s.kind == "new":
            print(f"  step {s.index}: {s.added_part} touches nothing before it: a new subassembly, "
                  f"fixed part {s.bottom_part}, posture {s.direction} ({s.up} up), CoG {s.cog_height * 1e3:.1f} mm")
            continue
        others = [p for p in s.fixed_parts if p != s.bottom_part]
        on_jig = f" (+{len(others)} part(s) on it)" if others else ""
        moving = "+".join(s.moving_parts) if len(s.moving_parts) <= 3 else f"{len(s.moving_parts)} parts"
        print(f"  step {s.index}: fixed part {s.bottom_part}{on_jig}, posture {s.direction}, {s.up} up / "
              f"{s.down} face down, CoG {s.cog_height * 1e3:.1f} mm; lower {moving} onto it")
    if not plan.complete:
        print(f"  stopped: {plan.stop_reason}")
    ev = fixing_events(plan)
    print(f"  jig events: {ev['new']} new subassembly base(s), {ev['refix']} re-fix(es)")
    if args.json is not None:
        from arcell_msgs_py.fixing import plan_to_data

        data = plan_to_data(plan)
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(data, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0 if plan.complete else 1
