"""Soft-jig validation in the simulated cell (§4.6.3, §4.6.4, Fig 4.9) and planner timing (§4.5).

`arcell bench jig [--place N] [--hold N] [--json OUT]`
Placement: motor P1, P2 and plate P1-P4 (Fig 4.5) grasped, placed on the vented jig, pressed,
vacuum on, released: posture kept N/N (default 10). Holding: motor and plate P1, P2 pushed along the
70 mm line from a, b, c (Fig 4.6), N trials each (default 5): the Fig 4.9 table, the qualitative
finding (low postures hold, tall postures pushed high fail) and the cells the text states. The
planner's postures for Table 4.2's cases are checked to be kept and to hold under the step's load.
Timing: Algorithm 1 on a 33-part product with known relations (target <= 100 ms).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def synthetic_relations(n: int, rng: np.random.Generator):
    """A 33-part-style product: a stack of n boxes, each touching the one below and 1-2 others,
    removable upwards (+z) and sideways where nothing blocks. ids, C, M, props."""
    from arcell.fixing import planner as fx

    ids = [f"p{i:02d}" for i in range(n)]
    C = np.zeros((n, n), dtype=np.int8)
    M = {d: np.zeros((n, n), dtype=np.int8) for d in fx.DIRECTIONS}
    props = {}
    for i in range(n):
        if i:
            C[i, i - 1] = 1
            for j in rng.choice(i, size=min(i, 2), replace=False):
                C[i, j] = 1
        for j in range(i):  # part i is above all earlier ones: it leaves them upwards
            M["+z"][j, i] = M["-z"][i, j] = 1
            if rng.random() < 0.3:
                M["+x"][j, i] = M["-x"][i, j] = 1
        lo = np.array([-0.02, -0.02, 0.01 * i])
        hi = np.array([0.02, 0.02, 0.01 * (i + 1)])
        pts = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        props[ids[i]] = fx.MassProps.from_points(0.01 + 0.1 * rng.random(), (lo + hi) / 2, pts)
    return ids, C, M, props


def time_planner(n: int = 33, repeats: int = 50) -> dict:
    from arcell.fixing import planner as fx

    ids, C, M, props = synthetic_relations(n, np.random.default_rng(0))
    fx.plan_fixing(ids, ids, C, M, props)  # warm up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        plan = fx.plan_fixing(ids, ids, C, M, props)
        times.append(time.perf_counter() - t)
    assert plan.complete and len(plan.steps) == n - 1
    return {"parts": n, "median_ms": 1e3 * float(np.median(times)), "max_ms": 1e3 * float(np.max(times))}


def time_belt_drive(planner, seq, removal, repeats: int = 50) -> dict:
    """Algorithm 1 on belt_drive once its relations and mass properties are known (planner's cache warm)."""
    planner.plan("belt_drive", seq, removal)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        planner.plan("belt_drive", seq, removal)
        times.append(time.perf_counter() - t)
    return {"parts": len(seq), "median_ms": 1e3 * float(np.median(times)), "max_ms": 1e3 * float(np.max(times))}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="arcell bench jig", description=__doc__.splitlines()[0])
    ap.add_argument("--place", type=int, default=10, help="placement trials per posture (default 10)")
    ap.add_argument("--hold", type=int, default=5, help="holding trials per posture and direction (default 5)")
    ap.add_argument("--plan-trials", type=int, default=3, help="trials per planned step posture (default 3)")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)

    from arcell.fixing import validation as v
    from arcell.fixing.service import JigPlanner
    from arcell.products import load_product
    from sim.cell import Cell
    from sim.params import CellParams

    vp = v.ValidationParams(placement_trials=args.place, holding_trials=args.hold)
    product = load_product("motor_plate_bolts")
    cell = Cell(CellParams(renderer="tiny", real_time=False, gripper_force=vp.gripper_force))
    ok = True
    result: dict = {}

    t0 = time.perf_counter()
    postures = v.default_postures(product)
    placement = v.run_placement(cell, product, postures["motor"] + postures["plate"], vp)
    print(f"placement (§4.6.3, Fig 4.5): grasp, place on the vented jig, press, vacuum, release  [{time.perf_counter() - t0:.1f} s]")
    for name, r in placement.items():
        reasons = sorted({x["reason"] for x in r["records"]} - {""})
        print(f"  {name:10s} up {r['posture'].up}: kept {r['kept']}/{r['trials']}" + (f"  ({', '.join(reasons)})" if reasons else ""))
        ok &= r["kept"] == r["trials"]
    result["placement"] = {k: {"kept": r["kept"], "trials": r["trials"]} for k, r in placement.items()}

    t0 = time.perf_counter()
    holding = v.run_holding(cell, product, v.holding_postures(product), vp)
    print(f"holding (§4.6.4, Fig 4.9): 70 mm push, success = jig carried >= 63 mm  [{time.perf_counter() - t0:.1f} s]")
    print("  directions: horizontal along the weak axis at %s of the part height (a, b, c)" %
          ", ".join(f"{h:.1f}" for h in vp.push_heights))
    print(f"  {'posture':10s} {'dir':3s} {'success':>8s} {'max force N':>12s} {'carried mm':>11s}")
    for (name, d), r in holding.items():
        print(f"  {name:10s} {d:3s} {r['success']}/{r['trials']:<6d} {r['force']:12.1f} {r['carried_mm']:11.1f}")
    finding, why = v.qualitative_finding(holding)
    print(f"  finding 'low postures hold, tall postures pushed high fail': {'reproduced' if finding else 'NOT reproduced'}")
    for line in why:
        print(f"    {line}")
    ok &= finding
    cmp = v.compare_with_paper(holding)
    agree = sum((rate > 0.5) == paper for _, _, paper, rate in cmp)
    print(f"  cells stated in the text: {agree}/{len(cmp)} agree")
    for name, d, paper, rate in cmp:
        if (rate > 0.5) != paper:
            print(f"    {name}-{d}: paper {'holds' if paper else 'fails'}, sim {rate:.0%}")
    result["holding"] = {f"{k[0]}-{k[1]}": {"success": r["success"], "trials": r["trials"], "force_n": r["force"],
                                            "carried_mm": r["carried_mm"]} for k, r in holding.items()}
    result["paper_cells_agree"] = [agree, len(cmp)]

    planner = JigPlanner()
    print("planner's postures (Table 4.2) in the sim: placement kept, held under the step's assembly load")
    result["plan"] = []
    for case, seq in (("1", ["motor", "plate", "bolts"]), ("2", ["plate", "bolts", "motor"])):
        plan = planner.plan("motor_plate_bolts", seq)
        for r in v.check_plan(cell, product, plan, vp, trials=args.plan_trials):
            label = v.fig_4_5_label(r["fixed_part"], r["posture"].up) if len(r["posture"].parts) == 1 else ""
            print(f"  case {case} step {r['step']}: {r['direction']} / {r['fixed_part']} ({'+'.join(r['posture'].parts)}, "
                  f"{r['posture'].up} up{', Fig 4.5 ' + label if label else ''}): kept {r['kept']}/{r['trials']}, "
                  f"held {r['held']}/{r['trials']}")
            ok &= r["kept"] == r["trials"] and r["held"] == r["trials"]
            result["plan"].append({"case": case, "step": r["step"], "posture": r["direction"], "fixed_part": r["fixed_part"],
                                   "up": r["posture"].up, "kept": r["kept"], "held": r["held"], "trials": r["trials"]})

    # belt_drive with the sequence planner's order: each step's fixed posture under its assembly load
    # (information: Algorithm 1 picks by CoG, it does not know the jig's holding limits)
    from arcell.fixing.service import planned_sequence

    bd = load_product("belt_drive")
    seq, removal = planned_sequence(bd)
    bd_plan = planner.plan("belt_drive", seq, removal)
    rng = np.random.default_rng(vp.seed + 3)
    held = [v.assembly_load_trial(cell, bd, pz, vp, rng)["held"] for pz in v.plan_postures(bd_plan)]
    fails = [f"{s.index}:{s.bottom_part}({s.up} up, {len(s.fixed_parts)} on the jig)"
             for s, h in zip(bd_plan.steps, held) if not h]
    print(f"belt_drive ({len(bd.parts)} parts, planned sequence): {len(bd_plan.steps)} steps planned, "
          f"{sum(s.kind == 'new' for s in bd_plan.steps)} start a subassembly; fixed posture held under "
          f"the step's load (10 N down + 2 N sideways at the top) in {sum(held)}/{len(held)}")
    if fails:
        print(f"  not held: {', '.join(fails)}")
    result["belt_drive"] = {"steps": len(bd_plan.steps), "held": sum(held), "not_held": fails,
                            "new_subassemblies": sum(s.kind == "new" for s in bd_plan.steps)}

    timing = time_planner()
    print(f"planner timing, {timing['parts']} parts with known relations: median {timing['median_ms']:.2f} ms, "
          f"max {timing['max_ms']:.2f} ms (target <= 100 ms; shared machine, other load)")
    ok &= timing["median_ms"] <= 100.0
    result["timing"] = timing
    real = time_belt_drive(planner, seq, removal)
    print(f"planner timing, belt_drive ({real['parts']} parts, extracted relations, planned sequence): median "
          f"{real['median_ms']:.2f} ms, max {real['max_ms']:.2f} ms (target <= 100 ms)")
    ok &= real["median_ms"] <= 100.0
    result["timing_belt_drive"] = real
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    print("jig bench:", "OK" if ok else "FAILED")
    return 0 if ok else 1
