"""`arcell plan PRODUCT [--json FILE] [--plot DIR] [--seed N]`: an assembly sequence from CAD, no ROS needed."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

HELP = "plan an assembly sequence from CAD (no ROS needed)"


def add_arguments(p) -> None:
    p.add_argument("product", help="built-in product name, product folder or scene file")
    p.add_argument("--json", type=Path, help="write the plan (sequence, fitness, max_cstd, pareto, timing_s) to FILE")
    p.add_argument("--plot", type=Path, help="write pareto.png and convergence.png (like Fig 3.23) into DIR")
    p.add_argument("--seed", type=int, help="random seed (default: the params file's)")
    p.add_argument("--generations", type=int, help="generations per run (default: the params file's, 100)")
    p.add_argument("--iterations", type=int, help="independent runs pooled (default: the params file's, 10)")
    p.add_argument("--objective", choices=("nsga2", "A", "B", "C"), help="NSGA-II over (A, C) or one fitness")
    p.add_argument("--params", type=Path, help="sequence_planner params file (default params/sequence_planner.yaml)")
    p.add_argument("--max-fit-overlap", type=float, metavar="FRAC",
                   help="accept interference fits (press/thread/snap) up to this share of the smaller part "
                        "(default: the params file's max_fit_overlap_frac, 0.35)")
    p.add_argument("--max-overlap", type=float, metavar="FRAC",
                   help="forgive other assembled-pose overlaps up to this share (default max_overlap_frac, 0.05)")
    p.add_argument("--max-repair-volume", type=float, metavar="PCT",
                   help="refuse a mesh repair that changes a part's volume by more than PCT %% (default 1)")
    p.add_argument("--cell-feasible", action="store_true",
                   help="a sequence the cell's two-finger hands can do first (fewest tilts, steps without a "
                        "collision-free grasp, new bases), then the objectives")
    p.add_argument("--recheck", action="store_true", help="re-check the sequence with an independent fcl sweep")
    p.add_argument("--quiet", action="store_true", help="no progress output")


class _Progress:
    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.t0 = time.perf_counter()
        self.last = ("", -1)

    def __call__(self, stage: str, frac: float) -> None:
        if self.quiet:
            return
        pct = int(frac * 10) * 10
        if (stage, pct) == self.last:
            return
        self.last = (stage, pct)
        label = {"rays": "rasterising parts", "pairs": "two-part relations", "optimise": "NSGA-II runs"}.get(stage, stage)
        print(f"  [{time.perf_counter() - self.t0:6.2f} s] {label}: {pct:3d} %", file=sys.stderr, flush=True)


def run(args) -> int:
    import dataclasses

    from arcell import params as params_mod
    from arcell.planning.planner import SequencePlannerParams, overlap_lines, plan_product, plan_to_dict
    from arcell.products import load_product

    try:
        p = params_mod.load(SequencePlannerParams, "sequence_planner", args.params)
        over = {k: v for k, v in (("seed", args.seed), ("generations", args.generations),
                                  ("iterations", args.iterations), ("objective", args.objective),
                                  ("max_fit_overlap_frac", args.max_fit_overlap), ("max_overlap_frac", args.max_overlap),
                                  ("max_repair_volume_pct", args.max_repair_volume),
                                  ("cell_feasible", args.cell_feasible or None)) if v is not None}
        p = dataclasses.replace(p, product=args.product, **over)
    except (OSError, ValueError) as exc:
        print(f"arcell plan: bad parameters: {exc}", file=sys.stderr)
        return 2
    progress = _Progress(args.quiet)
    try:
        product = load_product(args.product, repair=p.repair())
        for pid, rep in product.repairs.items():
            if rep.changed and not args.quiet:
                print(f"  repaired {pid}: {rep.summary()}", file=sys.stderr)
        plan = plan_product(product, p.ga(), tol=p.tolerances(), progress=progress)
    except Exception as exc:  # bad product: name the part and the problem, exit non-zero
        print(f"arcell plan: cannot plan {args.product!r}: {exc}", file=sys.stderr)
        return 1
    data = plan_to_dict(plan, history=True)
    data["product"] = args.product
    data["product_name"] = product.name
    print(f"{args.product}: {len(data['order'])} parts, best of {len(plan.result.pareto)} Pareto sequences (max A + C)")
    print(f"{'step':>4}  {'part':<28} {'direction':<9} {'CSTD':>4}")
    for k, s in enumerate(data["sequence"], 1):
        print(f"{k:>4}  {s['part']:<28} {s['direction']:<9} {s['cstd']:>4}")
    b = plan.best
    print(f"fitness A (Eq 3.3) {b.A:g}, B (Eq 3.4) {b.B:g}, C (Eq 3.5) {b.C:g}; max CSTD H (Eq 3.2) {b.max_cstd}; "
          f"{'feasible' if b.feasible else 'INFEASIBLE'}; Pareto set {len(plan.result.pareto)}")
    t = plan.timing_s
    print(f"time: relations {t['relations']:.2f} s ({t['pairs_computed']} pairs), optimisation {t['optimise']:.2f} s, "
          f"total {t['total']:.2f} s")
    if plan.cell is not None:
        print(f"cell: {plan.cell['steps_with_issues']} step(s) the two-finger hands cannot do, new bases "
              f"{', '.join(plan.cell['new_bases']) or 'none'}")
        for i in plan.cell["issues"]:
            print(f"  step {i['index'] + 1} {i['part']}: {i['kind']}: {i['detail']}")
    ovs = plan.relations.overlaps
    print(f"overlaps in the assembled pose: {len(ovs)}" + ("" if ovs else " (none)"))
    for line in overlap_lines(ovs):
        print(f"  {line}")
    if plan.infeasibility is not None:
        print("why infeasible:")
        for r in plan.infeasibility["stuck"]:
            print(f"  {r['part']} cannot leave in any of the 6 directions; minimal blocking set "
                  f"{{{', '.join(r['blockers'])}}} (removing it frees {r['part']} along {r['direction']})")
            for q, c in r["causes"].items():
                print(f"    {q}: {c}")
        if not plan.infeasibility["stuck"]:
            print(f"  {plan.infeasibility['text']}")
    rc = 0 if b.feasible else 1
    if args.recheck:
        from arcell.planning.recheck import recheck_sequence

        problems = recheck_sequence(product, b.order, b.directions, ring_scale=plan.relations.ring_scale)
        print("independent sweep re-check: " + ("feasible" if not problems else "; ".join(problems)))
        data["recheck"] = problems
        rc = rc or (1 if problems else 0)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(data, indent=1) + "\n")
        print(f"wrote {args.json}")
    if args.plot is not None:
        for path in plot(data, args.plot):
            print(f"wrote {path}")
    return rc


def plot(data: dict, out_dir: Path) -> list[Path]:
    """pareto.png (fitness 1 vs fitness 2 of the Pareto set, best sum marked) and convergence.png (Fig 3.23 (a))."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    fig, ax = plt.subplots(figsize=(5, 4))
    A = [s["A"] for s in data["pareto"]]
    C = [s["C"] for s in data["pareto"]]
    ax.scatter(A, C, c="tab:red", label="Pareto set")
    ax.scatter([data["fitness"]["A"]], [data["fitness"]["C"]], c="tab:blue", s=80, marker="o", label="best A + C")
    ax.set_xlabel("fitness 1 (A, Eq 3.3)")
    ax.set_ylabel("fitness 2 (C, Eq 3.5)")
    ax.set_title(f"{data.get('product_name', data['product'])}: final Pareto set")
    ax.legend()
    fig.tight_layout()
    paths.append(out_dir / "pareto.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    h = data.get("history") or {}
    if h.get("mean_A"):
        fig, ax = plt.subplots(figsize=(6, 4))
        g = range(1, len(h["mean_A"]) + 1)
        ax.plot(g, h["mean_A"], c="tab:red", label="fitness 1 (A), population mean")
        ax.plot(g, h["mean_C"], c="tab:green", label="fitness 2 (C), population mean")
        ax.set_xlabel("generation")
        ax.set_ylabel("fitness")
        ax2 = ax.twinx()
        ax2.plot(g, h["n_feasible"], c="tab:gray", ls="--", label="feasible sequences")
        ax2.set_ylabel("feasible sequences (of %d)" % h.get("pop_size", 0))
        ax.set_title("convergence (mean over runs)")
        lines = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
        labels = ax.get_legend_handles_labels()[1] + ax2.get_legend_handles_labels()[1]
        ax.legend(lines, labels, loc="lower right", fontsize=8)
        fig.tight_layout()
        paths.append(out_dir / "convergence.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)
    return paths
