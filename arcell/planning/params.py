"""The sequence planner's parameters, apart from the planner: the node declares and checks them before it
has imported the geometry and GA code (trimesh, pymoo; about 1-2 s), which it loads in the background."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

from arcell.params import doc

if TYPE_CHECKING:
    from arcell.planning.relations import Tolerances

OBJECTIVES = ("nsga2", "A", "B", "C")
ENGINES = ("fast", "pymoo")


@dataclass(frozen=True)
class GAParams:
    """Genetic-algorithm parameters (Table 3.1)."""

    generations: int = doc("generation updates per run (Table 3.1: 100)", default=100)
    iterations: int = doc("independent runs pooled into the result (Table 3.1: 10)", default=10)
    pop_size: int = doc("chromosomes per generation; 0 = the number of parts (Table 3.1)", default=0)
    init: str = doc("initialisation: 'rearrange' (§3.5.1) or 'random'", default="rearrange")
    objective: str = doc("'nsga2' over (A, C), or one of 'A', 'B', 'C' for the single-objective GA",
                         default="nsga2")
    crossover_rate: float = doc("share of matings by crossover (§3.5.2: 0.2)", default=0.2)
    mutation_rate: float = doc("share of matings by mutation (0.1)", default=0.1)
    cut_and_paste_rate: float = doc("share of matings by cut-and-paste (0.35)", default=0.35)
    break_and_join_rate: float = doc("share of matings by break-and-join (0.35)", default=0.35)
    seed: int = doc("random seed: the same seed and product give the same plan", default=0)
    engine: str = doc("'fast' (lean NSGA-II loop) or 'pymoo' (pymoo's NSGA2 / GA with the same operators)",
                      default="fast")
    cell_feasible: bool = doc("minimise first the steps the cell's two-finger hands cannot do (a tilt of the "
                              "sub-assembly, no collision-free grasp, a second subassembly: "
                              "arcell.planning.cell_feasible), then new bases, then the objectives; the fixing "
                              "plan keeps the posture (false: the dissertation's objectives alone)", default=False)

    def __post_init__(self):
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {self.engine!r}")
        if self.generations < 1 or self.iterations < 1:
            raise ValueError("generations and iterations must be >= 1")
        if self.pop_size < 0:
            raise ValueError("pop_size must be >= 0 (0 = number of parts)")
        if self.init not in ("rearrange", "random"):
            raise ValueError(f"init must be 'rearrange' or 'random', got {self.init!r}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        rates = self.rates
        if min(rates.values()) < 0 or sum(rates.values()) <= 0:
            raise ValueError("operator rates must be >= 0 and not all zero")
        if self.seed < 0:
            raise ValueError("seed must be >= 0")

    @property
    def rates(self) -> dict[str, float]:
        return {"crossover": self.crossover_rate, "mutation": self.mutation_rate,
                "cut_and_paste": self.cut_and_paste_rate, "break_and_join": self.break_and_join_rate}


@dataclass(frozen=True)
class SequencePlannerParams:
    """Parameters of the sequence_planner node."""

    product: str = doc("built-in product name or product folder path to plan", default="belt_drive")
    generations: int = doc("generation updates per run (Table 3.1: 100)", default=100)
    iterations: int = doc("independent runs pooled into the result (Table 3.1: 10)", default=10)
    pop_size: int = doc("chromosomes per generation; 0 = the number of parts", default=0)
    init: str = doc("initialisation: 'rearrange' (§3.5.1) or 'random'", default="rearrange")
    objective: str = doc("'nsga2' over (A, C), or 'A', 'B', 'C' for the single-objective GA", default="nsga2")
    seed: int = doc("random seed: the same seed and product give the same plan", default=0)
    engine: str = doc("'fast' NSGA-II loop or 'pymoo'", default="fast")
    cell_feasible: bool = doc("plan a sequence the cell's two-finger hands can do: fewest steps with a tilt, no "
                              "collision-free grasp or a second subassembly, then fewest new bases, then the "
                              "objectives (the fixing plan keeps the posture); false: the dissertation's objectives",
                              default=False)
    replan_generations: int = doc("generations per run of a warm-started replan (the previous Pareto set seeds it)",
                                  default=20)
    replan_iterations: int = doc("independent runs of a warm-started replan (each starts from the previous Pareto set)",
                                 default=3)
    max_overlap_frac: float = doc("an assembled-pose overlap that is not a fit is refused beyond this share of the "
                                  "smaller part (below: CAD noise, forgiven)", default=0.05)
    max_fit_overlap_frac: float = doc("an interference fit (press/thread/snap: a thin shell round an axis) is "
                                      "accepted up to this share of the smaller part", default=0.35)
    max_repair_volume_pct: float = doc("mesh repair on load is refused when closing holes would change a part's "
                                       "volume by more than this (%)", default=1.0)
    plan_on_start: bool = doc("plan the product once at start-up", default=True)
    watch_period_s: float = doc("how often a product folder is checked for changes on disk (0 = never)",
                                default=2.0)
    plan_cache_dir: str = doc("folder of the last good plan per product: a restarted node serves it at once "
                              "(empty: no cache)", default="runs/plan_cache")

    def __post_init__(self):
        if not self.product.strip():
            raise ValueError("product must name a built-in product or a folder")
        if self.watch_period_s < 0:
            raise ValueError("watch_period_s must be >= 0")
        if self.replan_generations < 1 or self.replan_iterations < 1:
            raise ValueError("replan_generations and replan_iterations must be >= 1")
        for name in ("max_overlap_frac", "max_fit_overlap_frac"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if not self.max_repair_volume_pct >= 0:
            raise ValueError("max_repair_volume_pct must be >= 0")
        self.ga()  # validates the GA fields

    def tolerances(self, base: Tolerances | None = None) -> Tolerances:
        """Relation tolerances with this node's overlap limits."""
        from arcell.planning.relations import Tolerances

        return dataclasses.replace(base or Tolerances(), max_overlap_frac=self.max_overlap_frac,
                                   max_fit_overlap_frac=self.max_fit_overlap_frac)

    def repair(self):
        """Mesh repair tolerances with this node's volume limit."""
        from arcell.products.repair import RepairParams

        return RepairParams(max_volume_change_pct=self.max_repair_volume_pct)

    def ga(self) -> GAParams:
        return GAParams(generations=self.generations, iterations=self.iterations, pop_size=self.pop_size,
                        init=self.init, objective=self.objective, seed=self.seed, engine=self.engine,
                        cell_feasible=self.cell_feasible)
