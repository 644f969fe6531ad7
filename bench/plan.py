"""Sequence planner speed (§3.7, Tables 3.4 / 5.1): cold plan, replan after a part swap, relation scaling.

`arcell bench plan [--repeats N] [--ga-scaling] [--json OUT]`
Cold: belt_drive from an empty relation cache, relations + NSGA-II with the node's parameters
(params/sequence_planner.yaml: 100 generations x 10 iterations), target <= 5 s. Replan: the node's
core (SequencePlanner) after one part swap, belt_drive -> belt_drive_big_pulley and
belt_drive_long_shaft (relation cache + warm start from the previous Pareto set), target <= 1 s.
``--tiled N``: a plan of N side-by-side copies of case_study_1 (40 = 200 parts, target <= 60 s),
with the optimiser's cost per generation (median over the progress reports) and of a run's initial
population. Scaling: relation extraction for about 10 / 33 / 66 / 100 parts (a belt_drive subset, belt_drive,
2 and 4 side-by-side copies cut to 100), target <= 30 s at 100 parts. The dissertation took 0.336 h
per generation and 6.3 h per plan. The best N of ``--repeats`` runs is reported (a shared machine).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from pathlib import Path

DISSERTATION_S_PER_GENERATION = 0.336 * 3600
DISSERTATION_S_PER_PLAN = 6.3 * 3600


def _cold(product, ga, repeats: int) -> dict:
    from arcell.planning.planner import plan_product
    from arcell.planning.recheck import recheck_sequence
    from arcell.planning.relations import RelationCache

    best = None
    for _ in range(repeats):
        c = time.process_time()
        plan = plan_product(product, ga, cache=RelationCache())
        plan.timing_s["cpu"] = time.process_time() - c
        if best is None or plan.timing_s["total"] < best.timing_s["total"]:
            best = plan
    b = best.best
    problems = recheck_sequence(product, b.order, b.directions, ring_scale=best.relations.ring_scale)
    gens = ga.generations * ga.iterations
    return {"relations_s": best.timing_s["relations"], "optimise_s": best.timing_s["optimise"],
            "total_s": best.timing_s["total"], "cpu_s": best.timing_s["cpu"], "generations": gens,
            "s_per_generation": best.timing_s["optimise"] / gens, "feasible": b.feasible,
            "recheck_ok": not problems, "max_cstd": b.max_cstd, "A": b.A, "C": b.C, "pareto": len(best.result.pareto)}


def _replans(repeats: int) -> list[dict]:
    from arcell.params import load
    from arcell.planning.planner import SequencePlanner, SequencePlannerParams

    base = load(SequencePlannerParams, "sequence_planner")
    rows = []
    for swap in ("belt_drive_big_pulley", "belt_drive_long_shaft"):
        best = None
        for _ in range(repeats):
            sp = SequencePlanner(dataclasses.replace(base, product="belt_drive"))
            ok, msg = sp.plan()
            if not ok:
                raise RuntimeError(msg)
            sp.set_params(dataclasses.replace(base, product=swap))
            t, c = time.perf_counter(), time.process_time()
            ok, msg = sp.plan(warm_start=True)
            wall, cpu = time.perf_counter() - t, time.process_time() - c
            if not ok:
                raise RuntimeError(msg)
            d = sp.data
            row = {"swap": swap, "wall_s": wall, "cpu_s": cpu, "relations_s": d["timing_s"]["relations"],
                   "optimise_s": d["timing_s"]["optimise"], "pairs_computed": d["relations"]["pairs_computed"],
                   "pairs": d["relations"]["pairs"], "feasible": d["feasible"], "max_cstd": d["max_cstd"],
                   "generations": base.replan_generations, "iterations": base.replan_iterations}
            if best is None or row["wall_s"] < best["wall_s"]:
                best = row
        rows.append(best)
    return rows


def _tiled(copies: int, ga) -> dict:
    from arcell.planning.planner import plan_product
    from arcell.planning.recheck import recheck_sequence
    from arcell.planning.relations import RelationCache
    from arcell.products import load_product
    from arcell.products.builtin import replicate

    product = replicate(load_product("case_study_1"), copies)
    marks: list[tuple[float, float]] = []  # (runs done, time) at each generation and at each run's end

    def progress(phase: str, frac: float) -> None:
        if phase == "optimise":
            marks.append((frac * ga.iterations, time.perf_counter()))

    c = time.process_time()
    plan = plan_product(product, ga, cache=RelationCache(), progress=progress)
    cpu = time.process_time() - c
    pairs = list(zip(marks, marks[1:]))
    steps = [(tb - ta) / ((b - a) * ga.generations) for (a, ta), (b, tb) in pairs if b > a]
    inits = [tb - ta for (a, ta), (b, tb) in pairs if b == a]  # a run's end, the next one's generation 0
    b = plan.best
    problems = recheck_sequence(product, b.order, b.directions, ring_scale=plan.relations.ring_scale)
    return {"parts": len(product.parts), "relations_s": plan.timing_s["relations"],
            "optimise_s": plan.timing_s["optimise"], "total_s": plan.timing_s["total"], "cpu_s": cpu,
            "s_per_generation": statistics.median(steps) if steps else None,
            "init_s": statistics.median(inits) if inits else None,
            "feasible": b.feasible, "recheck_ok": not problems, "A": b.A, "C": b.C, "max_cstd": b.max_cstd}


def _scaling(bd, repeats: int, with_ga: bool, ga) -> list[dict]:
    from arcell.planning.ga import SequenceProblem
    from arcell.planning.nsga import optimise
    from arcell.planning.relations import extract_relations
    from arcell.products.builtin import replicate, subset

    products = [subset(bd, bd.ids[:10]), bd, replicate(bd, 2),
                subset(replicate(bd, 4), replicate(bd, 4).ids[:100])]
    rows = []
    for prod in products:
        best = None
        for _ in range(repeats):
            R = extract_relations(prod)
            if best is None or R.stats["t_total_s"] < best.stats["t_total_s"]:
                best = R
        row = {"parts": best.stats["parts"], "pairs": best.stats["pairs"], "rays_s": best.stats["t_rays_s"],
               "pairs_s": best.stats["t_pairs_s"], "total_s": best.stats["t_total_s"]}
        if with_ga:
            res = optimise(SequenceProblem.from_relations(best), ga)
            row["ga_s"] = res.timing_s["optimise"]
            row["ga_feasible"] = res.best.feasible
        rows.append(row)
    return rows


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="arcell bench plan", description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2, help="runs per figure, the best is reported (default 2)")
    ap.add_argument("--ga-scaling", action="store_true", help="also time NSGA-II (100 x 10) at each scale")
    ap.add_argument("--tiled", type=int, default=0, metavar="N",
                    help="only plan N copies of case_study_1 (40 = 200 parts, target <= 60 s)")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)

    from arcell.params import load
    from arcell.planning.planner import SequencePlannerParams
    from arcell.products import load_product

    ga = load(SequencePlannerParams, "sequence_planner").ga()
    if args.tiled:
        r = _tiled(args.tiled, ga)
        print(f"{r['parts']} parts ({args.tiled} x case_study_1), NSGA-II {ga.generations} generations x "
              f"{ga.iterations} runs: relations {r['relations_s']:.1f} s + NSGA-II {r['optimise_s']:.1f} s = "
              f"{r['total_s']:.1f} s (CPU {r['cpu_s']:.1f} s; target <= 60 s)")
        print(f"  {1e3 * r['s_per_generation']:.1f} ms per generation; a run's initial population "
              f"{r['init_s']:.2f} s; best {'feasible' if r['feasible'] else 'INFEASIBLE'}, "
              f"fcl re-check {'ok' if r['recheck_ok'] else 'FAILED'}, A={r['A']:g} C={r['C']:g} max CSTD {r['max_cstd']}")
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps({"tiled": r}, indent=1) + "\n")
        return 0 if r["feasible"] and r["recheck_ok"] and r["total_s"] <= 60.0 else 1
    t = time.perf_counter()
    bd = load_product("belt_drive")
    load_s = time.perf_counter() - t
    ok = True

    cold = _cold(bd, ga, args.repeats)
    cold["load_s"] = load_s
    print(f"cold plan, belt_drive ({len(bd.parts)} parts), empty relation cache, NSGA-II {ga.generations} generations "
          f"x {ga.iterations} iterations (best of {args.repeats}):")
    print(f"  relations {cold['relations_s']:.2f} s + NSGA-II {cold['optimise_s']:.2f} s = {cold['total_s']:.2f} s "
          f"(CPU {cold['cpu_s']:.2f} s; target <= 5 s; loading the product {load_s:.2f} s more)")
    print(f"  {1e3 * cold['s_per_generation']:.2f} ms per generation (dissertation 0.336 h = "
          f"{DISSERTATION_S_PER_GENERATION:.0f} s: x{DISSERTATION_S_PER_GENERATION / cold['s_per_generation']:.1e}); "
          f"per plan x{DISSERTATION_S_PER_PLAN / cold['total_s']:.1e} faster than 6.3 h")
    print(f"  best sequence: {'feasible' if cold['feasible'] else 'INFEASIBLE'}, fcl re-check "
          f"{'ok' if cold['recheck_ok'] else 'FAILED'}, A={cold['A']:g} C={cold['C']:g} max CSTD {cold['max_cstd']}, "
          f"{cold['pareto']} Pareto")
    ok &= cold["feasible"] and cold["recheck_ok"] and cold["total_s"] <= 5.0

    replans = _replans(args.repeats)
    print("replan after one part swap (the node's core: load the product, relation cache, warm start, "
          f"{replans[0]['generations']} generations x {replans[0]['iterations']}):")
    for r in replans:
        print(f"  belt_drive -> {r['swap']}: {r['wall_s']:.2f} s (CPU {r['cpu_s']:.2f} s; relations {r['relations_s']:.2f} s, "
              f"{r['pairs_computed']}/{r['pairs']} pairs recomputed; NSGA-II {r['optimise_s']:.2f} s), "
              f"{'feasible' if r['feasible'] else 'INFEASIBLE'}, max CSTD {r['max_cstd']} (target <= 1 s)")
        ok &= r["feasible"] and r["wall_s"] <= 1.0

    rows = _scaling(bd, args.repeats, args.ga_scaling, ga)
    print("relation extraction scaling (empty cache each):")
    head = f"  {'parts':>5s} {'pairs':>6s} {'rays s':>7s} {'pairs s':>8s} {'total s':>8s}"
    print(head + ("  NSGA-II s" if args.ga_scaling else ""))
    for r in rows:
        line = f"  {r['parts']:5d} {r['pairs']:6d} {r['rays_s']:7.2f} {r['pairs_s']:8.2f} {r['total_s']:8.2f}"
        if args.ga_scaling:
            line += f"  {r['ga_s']:9.2f}{'' if r['ga_feasible'] else ' INFEASIBLE'}"
        print(line)
    print("  (target <= 30 s at 100 parts)")
    ok &= rows[-1]["total_s"] <= 30.0

    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"cold": cold, "replan": replans, "scaling": rows}, indent=1) + "\n")
    print("plan bench:", "OK" if ok else "over a target (see above)")
    return 0 if ok else 1
