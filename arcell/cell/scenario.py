"""The whole cell, headless: plan, fix, assemble with the dual arm, surprise part, replan, run report.

``arcell up --scenario NAME`` brings the graph up through the supervisor, then calls :func:`run`
here. NAME is a scenario of :data:`SCENARIOS` (a product with its surprise-part variants) or any
product (built-in name or folder; then without a surprise part). Phases, each timed in the report:

1. record: the recorder writes the run as a bag (run folder ``bag/``, MCAP);
2. collect: a short closed-loop collection of the product's distinct parts on the rotating stage
   (COCO set + coverage radar charts, cached per product in ``~/.cache/arcell/collections/``;
   arcell.cell.collect_phase); the planners plan meanwhile; a failure is a note in the report;
3. plan: the sequence planner's latched plan and the jig planner's fixing plan for it;
4. perception: the tray detector for the product (trained from simulator frames in a child
   process that :func:`prepare` starts before bring-up, so it overlaps bring-up, collection,
   planning and the first steps; cached per product in ``~/.cache/arcell/detectors/``); the
   ``detector`` node serves it (its checkpoint parameter is the cache path: the node loads the file
   when the training writes it); the first pick that needs it waits for it;
5. execute: every part is presented in the kitting tray, located from the detector node's
   detections of the overhead camera (GraphLink.detections_after; a miss is looked at once more
   from another view, and a part missed twice is not picked: the step fails), picked and assembled
   by the arms through the cell port the caller gave (``arcell up``: the cell_sim node);
6. surprise: after ``swap_after`` of the steps one not-yet-placed part is swapped for its
   variant: the planner's ``product`` parameter is set (SetParameters), it replans, the jig
   planner follows, and the remaining steps continue with the new plan (placed parts stay);
7. report: report.json + report.html in the run folder (arcell.cell.report).

Progress (arcell.cell.progress, through ``args.progress`` when ``arcell up`` gives one): every
phase is announced and timed, collection says part k/n, execution step k/n with an ETA, the
training its frames / step / loss as ``[detector]`` lines, and a heartbeat repeats the current
status after 7 s of silence; every line is also an event in ``<run>/progress.jsonl``. While the
scenario does not use the cell (``idle_cell``), the cell runs at wall-clock pace with its cameras
off.

With ``--chaos`` the detector and the sequence planner are SIGKILLed once each during execution;
the supervisor restarts them and the report lists the faults and recovery times.

This module is ROS-free: its caller hands it the graph and the cell port (arcell.cell.graph;
``arcell up`` builds them over ROS with ``arcell_nodes.cell_link``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from arcell.cell import report as rpt
from arcell.cell.executor import CellPort, ExecParams, Executor
from arcell.cell.graph import GraphLink, LinkError
from arcell.cell.progress import PROGRESS_FILE, Progress, eta, fmt_duration
from arcell.cell.sequence import executable_order
from arcell.cell.steps import steps_payload
from arcell.frames import rot_z
from arcell.params import PARAMS_DIR, doc, load
from arcell.supervision.spec import default_run_dir

log = logging.getLogger(__name__)

EXIT_OK, EXIT_STEPS_FAILED, EXIT_ABORTED = 0, 3, 4


@dataclass(frozen=True)
class ScenarioSpec:
    product: str
    swaps: tuple[str, ...] = ()  # variants of the product (same part ids, one part's mesh differs)
    swap_after: float = 0.4  # fraction of the steps done when the surprise part arrives


SCENARIOS: dict[str, ScenarioSpec] = {
    "belt_drive": ScenarioSpec("belt_drive", ("belt_drive_big_pulley", "belt_drive_long_shaft")),
    "case_study_1": ScenarioSpec("case_study_1", ("case_study_1_long_pin",)),
    "motor_plate_bolts": ScenarioSpec("motor_plate_bolts"),
}


@dataclass
class ScenarioParams:
    """Scenario settings (params/scenario.yaml, node name ``scenario``); cell_sim live parameters while it runs."""

    camera_rate_hz: float = doc("cell camera frames per sim second while assembling (the bag records them)",
                                default=0.5)
    real_time: bool = doc("pace physics to the wall clock (false: flat out, every camera tick rendered)",
                          default=False)
    clock_rate_hz: float = doc("cell /clock rate (sim time) while assembling: flat out, 100 Hz sim is ~600 "
                               "messages per wall second that every client must take in", default=25.0)
    plan_timeout_s: float = doc("longest wait for the planners' latched plans", default=180.0)
    detector_budget_s: float = doc("training budget of the tray detector when none is cached", default=240.0)
    detector_training: str = doc("what the tray detector learns from: 'collection' (the collect phase's "
                                 "marker-annotated set adapted to the tray scene; it trains after the collection) "
                                 "or 'simulator' (renders with the simulator's labels)", default="collection")
    detector_adapt: str = doc("adaptation of the collection to the tray scene: Original, BS or Mixed "
                              "(arcell.learning.tray_adapt)", default="BS")
    detector_cache: str = doc("folder of cached tray detectors (keyed by product content; ~ is the home folder)",
                              default="~/.cache/arcell/detectors")
    detector_nice: int = doc("CPU niceness of the tray detector's training process (it trains while the run goes "
                             "on: collection and planning come first)", default=5)
    use_detector: bool = doc("locate tray parts with the detector node (false: the pick takes the presented pose, "
                             "a labelled shortcut)", default=True)
    detect_score: float = doc("detection score a first look accepts", default=0.3)
    second_look_score: float = doc("detection score the second look (another view) accepts; the detector node "
                                   "publishes from this score on", default=0.15)
    tray_layout: str = doc("how parts are presented: 'pockets' (each in the next tray slot's holder in its assembly "
                           "orientation, turned a few degrees) or 'random' (anywhere in the tray at any azimuth: the "
                           "overhead look searches the whole tray, the hand-eye look every turn)", default="pockets")
    detection_wait_s: float = doc("longest wall wait for the detector node's detections of a frame (a node that "
                                  "is down holds the pick this long, then the look counts as a miss)", default=90.0)
    record_topics: list[str] = doc("topics the run's bag records", default_factory=lambda: [
        "/clock", "/cell/joint_states", "/cell/part_ids", "/cell/ground_truth/part_poses",
        "/cell/overhead/image_raw", "/cell/overhead/camera_info", "/planning/assembly_plan",
        "/planning/fixing_plan", "/perception/detections", "/diagnostics", "/collection/image_raw",
        "/collection/camera_info", "/collection/annotations", "/recording/progress"])
    chaos_first_after_s: float = doc("--chaos: first kill this long after execution starts", default=3.0)
    chaos_interval_s: float = doc("--chaos: seconds between a recovery and the next kill", default=8.0)
    surprise_learn: bool = doc("the surprise part is learned in the run: a short collection of it on the rotating "
                               "stage, then a fine-tune of the tray detector (from its checkpoint, on the old set + "
                               "the new part's cut-outs) that the detector node serves before the part is picked",
                               default=True)
    surprise_budget_s: float = doc("the surprise fine-tune's wall budget (cut-outs, backgrounds and training)",
                                   default=90.0)
    surprise_max_frames: int = doc("frames the surprise part's collection renders at most (it stops earlier when "
                                   "every (viewpoint, azimuth sector) bin holds a kept frame)", default=24)
    surprise_precision: str = doc("the fine-tune's arithmetic: auto (bf16 where the CPU runs it natively: AMX / "
                                  "AVX512-BF16), fp32 or bf16", default="auto")
    surprise_new_share: float = doc("share of the parts pasted into the fine-tune's tray frames that are the new part",
                                    default=0.5)
    surprise_reuse: bool = doc("reuse a cached collection and fine-tune of the surprise part (false: learn it "
                               "again in every run)", default=False)
    collect: bool = doc("short collection session of the product's distinct parts on the rotating stage "
                        "(COCO set + coverage radar charts; cached per product)", default=True)
    collect_max_parts: int = doc("distinct parts (identical meshes count once) the collection covers", default=40)
    collect_budget_s: float = doc("wall seconds after which the collection starts no further part", default=180.0)
    collect_cache: str = doc("folder of cached collections (keyed by product content; ~ is the home folder)",
                             default="~/.cache/arcell/collections")
    idle_cell: bool = doc("while the scenario does not use the cell (bring-up, collection, training, report) it "
                          "runs at wall-clock pace with its cameras off: flat out it burns a core and fills the bag",
                          default=True)
    insertion: str = doc("the executor's path (arcell.cell.executor.ExecParams.insertion): 'join' (the part joins "
                         "the assembly with collisions off for the last part of the insertion and is fastened, the "
                         "grasp a fixed constraint: every step scripted) or 'skill' (the physics path: friction "
                         "grasps, parts colliding through convex pieces, the compliant skill in cell_sim's arm "
                         "controller; cell_sim starts with grasp_model friction and part_collision pieces); "
                         "`arcell up --physics` is 'skill'", default="join")

    def __post_init__(self):
        from arcell.learning.tray_adapt import METHODS

        if self.detector_training not in ("collection", "simulator"):
            raise ValueError(f"detector_training must be 'collection' or 'simulator', got {self.detector_training!r}")
        if self.detector_adapt not in METHODS:
            raise ValueError(f"detector_adapt must be one of {METHODS}, got {self.detector_adapt!r}")
        if not 0 < self.second_look_score <= self.detect_score <= 1:
            raise ValueError("0 < second_look_score <= detect_score <= 1 required")
        if self.tray_layout not in ("pockets", "random"):
            raise ValueError(f"tray_layout must be 'pockets' or 'random', got {self.tray_layout!r}")
        if self.surprise_precision not in ("auto", "fp32", "bf16"):
            raise ValueError(f"surprise_precision must be auto, fp32 or bf16, got {self.surprise_precision!r}")
        if self.insertion not in ("join", "skill"):
            raise ValueError(f"insertion must be 'join' or 'skill', got {self.insertion!r}")
        if self.surprise_budget_s <= 0 or self.surprise_max_frames < 1 or not 0 < self.surprise_new_share <= 1:
            raise ValueError("surprise_budget_s > 0, surprise_max_frames >= 1 and 0 < surprise_new_share <= 1 "
                             "required")


def load_params(args) -> ScenarioParams:
    d = Path(getattr(args, "params_dir", None) or PARAMS_DIR)
    f = d / "scenario.yaml"
    P = load(ScenarioParams, "scenario", f) if f.is_file() else ScenarioParams()
    if getattr(args, "physics", False):  # arcell up --physics
        P = dataclasses.replace(P, insertion="skill")
    return P


def warm_collision_pieces(mesh_files, args=None, stop=lambda: False) -> dict[str, float]:
    """Cut each mesh's convex collision pieces (sim.collision) into the cache cell_sim reads (its collision_cache
    and part_collision_tol from the params dir), so that its spawns on the physics path load them instead of
    cutting them in the spawn service (a bearing plate took over the 30 s a service call waits). Part id -> wall s;
    raises _Interrupted between two meshes once ``stop()`` is true (SIGINT to arcell up)."""
    import trimesh

    from sim.cell import load_mesh
    from sim.collision import DEFAULT_CACHE, DecompositionParams, decompose, pieces_obj
    from sim.params import CellParams

    d = Path(getattr(args, "params_dir", None) or PARAMS_DIR)
    f = d / "cell_sim.yaml"
    cp = load(CellParams, "cell_sim", f) if f.is_file() else CellParams()
    cache = cp.collision_cache or DEFAULT_CACHE
    out = {}
    for pid, mesh in mesh_files.items():
        if stop():
            raise _Interrupted(f"interrupted (SIGINT/SIGTERM) while cutting collision pieces, before {pid}")
        t0 = time.monotonic()
        m = load_mesh(mesh)
        dec = decompose(trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.faces), process=False),
                        DecompositionParams(tol=cp.part_collision_tol), cache_dir=cache)
        pieces_obj(dec, cache)
        out[pid] = round(time.monotonic() - t0, 2)
    return out


def cell_physics_args(P: ScenarioParams) -> list[str]:
    """cell_sim's ROS arguments for the scenario's path: the physics path needs friction grasps and collision pieces
    (parameters read when the node starts)."""
    if P.insertion != "skill":
        return []
    return ["-p", "grasp_model:=friction", "-p", "part_collision:=pieces"]


def spec_for(name: str) -> ScenarioSpec:
    return SCENARIOS.get(name) or ScenarioSpec(name)


def _ros_list(values) -> str:
    return "[" + ", ".join(str(v) for v in values) + "]"


def prepare(name: str, specs, args):
    """Node settings for the scenario: the planner's product, the recorder's bag, the cell's pace."""
    spec, P = spec_for(name), load_params(args)
    if getattr(args, "run_dir", None) is None:
        args.run_dir = default_run_dir()
    run_dir = Path(args.run_dir).resolve()
    args.run_dir = run_dir
    extra = {}
    if P.use_detector and P.detector_training == "simulator":  # trains from now on, beside the bring-up
        args.tray_job = _start_detector(spec.product, run_dir, P)
    if P.use_detector:
        try:  # the detector node serves it: it loads the file once the training has written it
            extra["detector"] = ["-p", f"checkpoint:={_detector_path(spec.product, P)}", "-p", "camera:=overhead",
                                 "-p", f"score_threshold:={min(P.detect_score, P.second_look_score)}"]
        except Exception as exc:  # noqa: BLE001 - the product does not load: the run reports it
            log.warning("no tray detector path for %s: %s", spec.product, exc)
    extra.update({
        "sequence_planner": ["-p", f"product:={spec.product}"],
        "recorder": ["-p", f"output:={run_dir / 'bag'}", "-p", f"topics:={_ros_list(P.record_topics)}"],
        "cell_sim": ["-p", f"camera_rate_hz:={0.0 if P.idle_cell else P.camera_rate_hz}",
                     "-p", f"real_time:={str(P.idle_cell or P.real_time).lower()}",
                     "-p", f"clock_rate_hz:={P.clock_rate_hz}", *cell_physics_args(P)],
    })
    return [dataclasses.replace(s, ros_args=(*s.ros_args, *extra.get(s.name, ()))) for s in specs]


class _Phases:
    """Each phase: announced, timed into the report (0.1 s), with progress lines and a heartbeat meanwhile."""

    def __init__(self, report: rpt.RunReport, progress: Progress):
        self.report = report
        self.progress = progress

    @contextmanager
    def __call__(self, name: str, what: str = ""):
        t0 = time.monotonic()
        try:
            with self.progress.phase(name, what):
                yield
        finally:
            dt = time.monotonic() - t0
            self.report.phases[name] = round(self.report.phases.get(name, 0.0) + dt, 1)


def _cell_pace(link, P, busy: bool, progress: Progress) -> None:
    """Assembling: the scenario's pace and camera rate; otherwise (idle_cell) wall-clock pace, cameras off."""
    if not P.idle_cell:
        return
    values = ({"real_time": P.real_time, "camera_rate_hz": P.camera_rate_hz} if busy
              else {"real_time": True, "camera_rate_hz": 0.0})
    try:
        rejected = link.set_params("cell_sim", timeout=10.0, **values)
    except Exception as exc:  # noqa: BLE001 - a cell at the wrong pace is slower, not wrong
        rejected = [str(exc)]
    if rejected:
        log.warning("cell_sim pace %s not set: %s", values, rejected)
    else:
        progress.status(f"cell {'assembling' if busy else 'idle'}: {values}")


def _export(product_name: str, folder: Path):
    """The product and its meshes in metres (what the cell spawns)."""
    from arcell.products import load_product
    from arcell.products.format import mesh_file, save_product

    product = load_product(product_name)
    save_product(product, folder, units="m")
    meshes = {p.id: str(folder / mesh_file(p.id)) for p in product.parts}
    return product, meshes


def _wait_for(pred, timeout: float, period: float = 0.2):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        time.sleep(period)
    return None


def _execution_plan(product, plan: dict, placed: list[str]) -> tuple[list[str], list[str], dict, dict]:
    """What the cell executes: the planner's order, placed parts first, repaired so every part joins
    the one assembly, and Algorithm 1's fixing plan for that order (arcell.fixing, the jig planner's
    core). Relations are extracted once for both. Returns (order, directions, repair info, fixing plan).
    """
    from arcell.fixing.service import (
        JigPlanner,
        JigPlannerParams,
        relation_arrays,
        request_from_assembly_plan,
    )
    from arcell.planning.relations import extract_relations

    rel = extract_relations(product)
    dirs = dict(zip(plan["order"], plan["directions"]))
    order = placed + [p for p in plan["order"] if p not in placed]
    rep = executable_order(rel, order, [dirs[p] for p in order], base=order[0])
    info = {"planned": order, "executed": rep.order, "moved": rep.moved, "disconnected": rep.disconnected}
    if rep.order[:len(placed)] == placed:
        order, directions = rep.order, rep.directions
    else:  # the repair must not reorder what is already built
        directions = [dirs[p] for p in order]
        info.update(executed=order, note="repair would reorder placed parts")
    # a plan for the cell's hands (the sequence planner's cell_feasible) was judged with the fixing plan that keeps
    # the posture: the cell runs that one
    keep = bool(plan.get("params", {}).get("cell_feasible", False))
    jp = JigPlanner(JigPlannerParams(keep_posture=keep), load_product=lambda _n: product,
                    relations=lambda _p: relation_arrays(rel))
    req = request_from_assembly_plan({"product": product.name, "order": list(order), "directions": list(directions)})
    return order, directions, info, jp.plan_request(req).to_dict()


def run(name: str, supervisor, args, link: GraphLink, port: CellPort) -> int:
    """Run scenario ``name`` on a cell that is up; the exit code (EXIT_OK, EXIT_STEPS_FAILED, EXIT_ABORTED).

    link : the graph (plans, services, parameters, cell commands); closed here when the run ends.
    port : the executor's cell port over the same cell (``arcell up``: RosPort over ``link``).
    """
    spec, P = spec_for(name), load_params(args)
    run_dir = Path(args.run_dir)
    report = rpt.RunReport(product=spec.product, started=datetime.now(timezone.utc).isoformat(timespec="seconds"))
    progress = getattr(args, "progress", None)
    own_progress = progress is None
    if own_progress:
        progress = Progress(run_dir / PROGRESS_FILE).start()
    phase = _Phases(report, progress)
    chaos = None
    job = watch = None
    learning = None  # the surprise part's fine-tune (_SurpriseLearning)
    rc = EXIT_ABORTED
    t_run = time.monotonic()
    steps, shown, label = None, spec.product, "initial"  # what /cell/steps shows
    try:
        _cell_pace(link, P, False, progress)
        # the tray detector trains (first run only) in a child process while bring-up, collection, planning
        # and the first steps go on (prepare() started it; a caller without prepare() starts it here)
        # (from the collection: once it is done, below)
        if P.use_detector and P.detector_training == "simulator":
            job, watch = _begin_detector(getattr(args, "tray_job", None) or _start_detector(spec.product, run_dir, P),
                                         report, progress, P)
        with phase("record"):
            try:
                ok, msg = link.trigger("/recorder/start")
            except LinkError as exc:  # no recorder: the run goes on, unrecorded, and the report says so
                ok, msg = False, str(exc)
            report.bag = str(run_dir / "bag") if ok else None
            if not ok:
                report.notes.append(f"recorder did not start: {msg}")
        if P.collect:
            with phase("collect", "the product's distinct parts on the rotating stage"):
                _collect(spec.product, report, run_dir, P, supervisor, progress)
        if P.use_detector and P.detector_training == "collection":
            dataset = report.coverage.get("dataset") if not report.coverage.get("error") else None
            job, watch = _begin_detector(
                _start_detector(spec.product, run_dir, P, dataset=dataset) if dataset else
                (None, f"no tray detector: it is trained from the collection, and there is none "
                       f"({report.coverage.get('error') or 'collect: false'})"), report, progress, P)
        with phase("plan", "waiting for the sequence planner's plan"):
            plan = _wait_for(lambda: next((p for p in reversed(link.assembly_plans) if p.get("product") == spec.product),
                                          None), P.plan_timeout_s)
            if plan is None:
                raise LinkError(f"no assembly plan for {spec.product} within {P.plan_timeout_s:.0f} s")
            report.plans["initial"] = plan
            progress.status("waiting for the jig planner's fixing plan")
            node_fix = _wait_for(lambda: next((f for f in reversed(link.fixing_plans)
                                               if f.get("sequence") == plan["order"]), None), 60.0)
            report.fixing_plans["jig_planner_node_initial"] = node_fix
            product, meshes = _export(spec.product, run_dir / "product")
            progress.status("repairing the order for one jig and planning its fixing (Algorithm 1)")
            order, dirs, info, fixing = _execution_plan(product, plan, [])
            report.plans["executed_initial"] = {"order": order, "directions": dirs, **info}
            report.fixing_plans["initial"] = fixing
        if P.insertion == "skill":
            with phase("collision", "the parts' convex collision pieces (cut once per mesh, cached)"):
                cut = warm_collision_pieces(meshes, args, stop=lambda: _stopping(supervisor))
                progress.status(f"collision pieces of {len(cut)} parts in {sum(cut.values()):.1f} s")
        with phase("perception", "the tray detector"):
            detector = _Detector(job, report, progress, supervisor, phase, link, P)
            if job is None or job.done():
                detector.get()
            else:
                progress.note("the tray detector is still training: the steps go on, and the first pick that "
                              "needs it waits for it")
        frames = _FrameGrabber(link, run_dir)
        ex_ref: list = []
        locator = _NodeLocator(link, detector.get, ex_ref, P, progress) if P.use_detector else None
        ex = Executor(port, product, meshes, ExecParams(insertion=P.insertion, tray_layout=P.tray_layout),
                      locate=locator, frame=frames.grab)
        report.notes.append(f"execution path: insertion={P.insertion}" + (
            " (friction grasps, collision pieces, the compliant skill in cell_sim's arm controller)"
            if P.insertion == "skill" else " (join + fasten, fixed grasps: every step scripted)"))
        ex_ref.append(ex)
        if getattr(args, "chaos", False):
            from arcell.supervision import Chaos

            targets = [t for t in ("detector", "sequence_planner") if t in supervisor.nodes]
            chaos = Chaos(supervisor, targets, first_after_s=P.chaos_first_after_s,
                          interval_s=P.chaos_interval_s).start()
        _cell_pace(link, P, True, progress)
        with phase("execute", f"{len(order)} steps"):
            steps = list(zip(order, dirs))
            fix_steps = fixing["steps"]
            ex.set_plan(order, dirs, fix_steps)  # the look ahead before a hold of the camera arm reads it
            t_exec = time.monotonic()
            waited0 = report.phases.get("perception", 0.0)  # the ETA leaves out waiting for the detector
            progress.status(f"step 1/{len(steps)} {order[0]}: the base part onto the jig")
            _show_steps(link, shown, steps, report.steps, running=0)
            report.steps.append(ex.start(order[0], fix_steps[0]))
            _say_step(progress, report.steps[-1], 1, len(steps), t_exec + report.phases.get("perception", 0) - waited0)
            swap_at = _swap_step(spec, [p for p, _ in steps])
            k, label = 1, "initial"
            _show_steps(link, shown, steps, report.steps, running=1)
            while k < len(steps):
                if _stopping(supervisor):
                    raise _Interrupted(f"interrupted (SIGINT/SIGTERM) before step {k + 1}")
                if swap_at is not None and k == swap_at:
                    t_arrival = time.monotonic()
                    with phase("surprise_replan"):
                        new = _surprise(link, spec, ex, report, run_dir, [s[0] for s in steps[:k]], P,
                                        progress=progress)
                    if new is not None:
                        product, steps, fix_steps = new
                        ex.set_plan([p for p, _ in steps], [d for _, d in steps], fix_steps)
                        label = "after_surprise"
                        shown = getattr(product, "name", shown)
                        if P.use_detector and P.surprise_learn and locator is not None:
                            with phase("surprise_collect", "the surprise part on the rotating stage"):
                                _cell_pace(link, P, False, progress)
                                try:
                                    learning = _learn_surprise(link, spec, product, report, run_dir, P, t_arrival,
                                                               detector, progress, supervisor, phase)
                                finally:
                                    _cell_pace(link, P, True, progress)
                            locator.learning = learning
                    swap_at = None
                    _show_steps(link, shown, steps, report.steps, running=k, plan=label)
                part, d = steps[k]
                fstep = fix_steps[k - 1] if k - 1 < len(fix_steps) else None
                progress.status(f"step {k + 1}/{len(steps)} {part} {d}: in progress")
                rec = ex.step(k, part, d, fstep, plan=label)
                report.steps.append(rec)
                _say_step(progress, rec, k + 1, len(steps), t_exec + report.phases.get("perception", 0) - waited0)
                k += 1
                _show_steps(link, shown, steps, report.steps, running=k if k < len(steps) else None, plan=label)
        _cell_pace(link, P, False, progress)
        with phase("verify", "every part's pose at the end"):
            final = ex.final_errors()
            report.detection.update(_detection_figures(report.steps, locator, detector.ckpt if P.use_detector else None))
            report.detection["final_errors"] = {p: [round(e, 2), round(a, 2)] for p, (e, a) in final.items()}
            bad = [p for p, (e, a) in final.items() if e > ex.p.tolerance_mm or a > ex.p.tolerance_deg]
            for st in report.steps:  # what counts is where the part is at the end
                if st.part in final:
                    st.step_position_error_mm, st.step_angle_error_deg = st.position_error_mm, st.angle_error_deg
                    st.position_error_mm, st.angle_error_deg = final[st.part]
                    if st.part in bad and st.success:
                        st.success = False
                        st.note = (st.note + "; " if st.note else "") + "moved out of tolerance later in the run"
            report.images["the assembly at the end of the run"] = frames.grab("final") or ""
        report.success = all(s.success for s in report.steps) and len(report.steps) == len(product.ids)
        rc = EXIT_OK if report.success else EXIT_STEPS_FAILED
        _show_steps(link, shown, steps, report.steps, phase="done", plan=label)
    except (LinkError, ValueError, KeyError, _Interrupted) as exc:
        report.notes.append(f"run aborted: {type(exc).__name__}: {exc}")
        progress.note(f"run aborted: {exc}")
        if steps is not None:
            _show_steps(link, shown, steps, report.steps, phase="aborted", plan=label)
    finally:
        if watch is not None:
            watch.stop()
        if learning is not None:
            learning.finish(cancel=rc == EXIT_ABORTED)
        if job is not None and not job.done():
            if rc == EXIT_ABORTED:
                job.cancel()  # a run that ended early: no half-trained detector goes on in the background
            else:  # trained to the end, so the next run finds it in the cache
                try:
                    _Detector(job, report, progress, supervisor, phase).get()
                except _Interrupted:
                    job.cancel()
        with phase("report", "stopping the recorder, reading the bag back, writing the report"):
            if chaos is not None:
                progress.status("waiting for the chaos kills to recover")
                chaos.done.wait(timeout=60.0)
                chaos.cancel()
            progress.status("stopping the recorder")
            try:
                link.trigger("/recorder/stop", timeout=30.0)
            except Exception as exc:  # noqa: BLE001 - the report must still be written
                report.notes.append(f"recorder stop failed: {exc}")
            link.close()
            _faults(supervisor, report)
            progress.status("reading the bag back")
            _bag_check(report)
            progress.status("writing the report")
            _plots(report, run_dir)
            report.phases["total"] = round(time.monotonic() - t_run, 1)
            j, h = rpt.write(report, run_dir)
        s = report.summary()
        progress.note(f"{s['succeeded']}/{s['steps']} steps at their pose ({s['arm_built']} built by the arms, "
                      f"{s['scripted']} with simulator shortcuts: {s['shortcuts']}), max error "
                      f"{_num(s['max_position_error_mm'])} mm / {_num(s['max_angle_error_deg'])} deg; "
                      f"{s['total_s']} s in all; report {h}", phase="report")
        if own_progress:
            progress.close()
    return rc


def _num(v) -> str:
    return "?" if v is None else f"{v:.2f}"


def _say_step(progress: Progress, rec, k: int, n: int, t0: float) -> None:
    """'step k/n part dir: ok [arm] (0.12 mm, 0.05 deg), 12.3 s; ETA m:ss' on the console and in progress.jsonl."""
    left = eta(k, n, time.monotonic() - t0)
    progress.update(f"step {k}/{n} {rec.part} {rec.direction}: {'ok' if rec.success else 'FAILED'} [{rec.method}] "
                    f"({_num(rec.position_error_mm)} mm, {_num(rec.angle_error_deg)} deg) in {rec.duration_s:.1f} s"
                    f"{'; ETA ' + fmt_duration(left) if k < n else ''}{'; ' + rec.note if rec.note else ''}",
                    step=k, steps=n, part=rec.part, success=rec.success, eta_s=None if left is None else round(left, 1))


class _Interrupted(Exception):
    pass


def _show_steps(link, product: str, steps, records, running: int | None = None, phase: str = "execute",
                plan: str = "initial") -> None:
    """Publish the step states through the link (the dashboard shows them); never stops the run."""
    try:
        link.publish_steps(steps_payload(product, list(steps), list(records), running=running, phase=phase,
                                         plan=plan))
    except Exception as exc:  # noqa: BLE001 - a display must not stop the cell
        log.warning("publishing the step states failed: %s", exc)


def _stopping(supervisor) -> bool:
    """The supervisor was asked to stop (SIGINT/SIGTERM to arcell up) or a node failed for good."""
    ev = getattr(supervisor, "_stop_requested", None)
    return bool((ev is not None and ev.is_set()) or getattr(supervisor, "failure", None))


def _changed_parts(product: str, variant: str) -> list[str]:
    """Ids of the parts whose mesh differs between a product and its variant."""
    from arcell.products import load_product

    base, vp = load_product(product), load_product(variant)
    return [p.id for p in vp.parts
            if p.mesh.vertices.shape != base.part(p.id).mesh.vertices.shape
            or not np.allclose(p.mesh.bounds, base.part(p.id).mesh.bounds)]


def _swap_step(spec: ScenarioSpec, order: list[str]) -> int | None:
    """When the surprise part arrives: after ``swap_after`` of the steps, but before the latest-placed
    changed part of any variant is assembled (else the surprise would come too late to matter)."""
    if not spec.swaps:
        return None
    latest = max((min(order.index(p) for p in ch) for v in spec.swaps if (ch := _changed_parts(spec.product, v))),
                 default=None)
    if latest is None or latest < 1:
        return None
    return max(1, min(int(round(spec.swap_after * len(order))), latest))


def _surprise(link, spec: ScenarioSpec, ex: Executor, report: rpt.RunReport, run_dir: Path, placed: list[str], P,
              progress: Progress | None = None):
    """Swap a not-yet-placed part for its variant; replan through the nodes; the rest of the steps."""

    for variant in spec.swaps:
        changed = _changed_parts(spec.product, variant)
        if changed and not set(changed) & set(placed):
            break
    else:
        report.surprise = {"skipped": "every variant changes a part that is already placed"}
        return None
    t0 = time.monotonic()
    n_before = len(link.assembly_plans)
    plan, asked, rejected = None, False, []
    replan_called, replan_msg = False, None
    t_end = time.monotonic() + P.plan_timeout_s
    if progress is not None:
        progress.status(f"the surprise part {changed} of {variant}: waiting for the planner's new plan")
    # the planner may be down (restarting after a crash) and a restarted one starts with its old product:
    # set the parameter until a plan for the variant arrives
    while plan is None and time.monotonic() < t_end:
        try:
            rejected = link.set_params("sequence_planner", timeout=10.0, product=variant)
            asked = True
        except Exception as exc:  # noqa: BLE001 - not answering now: ask again
            log.warning("setting the planner's product failed (%s); trying again", exc)
        if rejected:
            report.surprise = {"variant": variant, "error": rejected}
            return None
        if asked and not replan_called:
            # the replanning service (std_srvs/Trigger), as `arcell replan` or `ros2 service call` would:
            # it answers once the new plan is published (the parameter's watch would also replan, later)
            try:
                replan_called, replan_msg = link.trigger("/sequence_planner/replan", timeout=60.0)
            except Exception as exc:  # noqa: BLE001 - a planner that is restarting: the loop asks again
                log.warning("the planner's replan service failed (%s); trying again", exc)
        plan = _wait_for(lambda: next((p for p in link.assembly_plans[n_before:] if p.get("product") == variant),
                                      None), 20.0 if asked else 2.0)
    if plan is None:
        report.surprise = {"variant": variant, "error": "no plan for the variant"}
        return None
    t_plan = time.monotonic() - t0
    if not replan_called:
        # ~/replan answered 'busy' while the parameter's own replan ran (the planner plans in a worker and
        # says so): ask once more now that it is done; it replans warm and answers with the new plan
        def variant_plans():
            return [p for p in link.assembly_plans[n_before:] if p.get("product") == variant]

        seen = len(variant_plans())
        try:
            replan_called, replan_msg = link.trigger("/sequence_planner/replan", timeout=60.0)
        except Exception as exc:  # noqa: BLE001 - the plan we have stands; the report says the service did not answer
            log.warning("the planner's replan service failed (%s)", exc)
        if replan_called and _wait_for(lambda: len(variant_plans()) > seen, 10.0):
            plan = variant_plans()[-1]
    node_fix = _wait_for(lambda: next((f for f in reversed(link.fixing_plans) if f.get("sequence") == plan["order"]),
                                      None), 60.0)
    t_fix = time.monotonic() - t0
    product, meshes = _export(variant, run_dir / "product_after_surprise")
    ex.set_product(product, meshes)
    order, dirs, info, fixing = _execution_plan(product, plan, placed)
    report.plans["after_surprise"] = plan
    report.plans["executed_after_surprise"] = {"order": order, "directions": dirs, **info}
    report.fixing_plans["jig_planner_node_after_surprise"] = node_fix
    report.fixing_plans["after_surprise"] = fixing
    report.surprise = {"variant": variant, "swapped_parts": changed, "after_step": len(placed),
                       "replan_s": round(t_plan, 2), "fixing_plan_s": round(t_fix, 2),
                       "planner_timing_s": plan.get("timing_s"), "placed_kept": placed,
                       "replan_service": replan_msg if replan_called else "not answered (the parameter's watch replanned)"}
    if progress is not None:
        progress.note(f"surprise part: {changed} of {variant}; replanned in {t_plan:.1f} s")
    return product, list(zip(order, dirs)), fixing["steps"]


def _learn_surprise(link, spec: ScenarioSpec, product, report: rpt.RunReport, run_dir: Path, P, t_arrival: float,
                    detector, progress: Progress, supervisor, phase):
    """The surprise part learned in the run: a short collection of it on the rotating stage (the collect
    phase's collector; its frames, annotations and live coverage go out through the link for the run's bag),
    then the fine-tune of the tray detector in a child process (:class:`_SurpriseLearning`). None when the
    collection failed (the report says why; the part is then looked for with the detector as it is)."""
    from arcell.cell.collect_phase import collect_product, short_params
    from arcell.perception import progress as live

    parts = list(report.surprise.get("swapped_parts") or [])
    info = report.surprise.setdefault("learning", {})
    info.update(parts=parts, arrival_s=0.0, budget_s=P.surprise_budget_s, max_frames=P.surprise_max_frames)
    params = short_params()
    hist = np.zeros((len(params.elevations_deg), params.azimuth_bins), int)
    seen = {"frames": 0, "annotated": 0, "kept": 0, "published": 0, "done": 0}
    t0 = time.monotonic()
    publish_frame = getattr(link, "publish_collection_frame", None)
    publish_progress = getattr(link, "publish_collection_progress", None)

    def say(label: str, stopped: str = "") -> None:
        if publish_progress is None:
            return
        rate = seen["frames"] / max(time.monotonic() - t0, 1e-6)
        values = live.live_values(label, hist, params.per_bin, params.elevations_deg, seen["frames"],
                                  seen["annotated"], seen["kept"], rate, seen["done"], len(parts), stopped)
        publish_progress(values, f"surprise part {label}: {seen['kept']} kept of {seen['frames']} frames")

    def on_frame(f) -> None:
        seen["frames"] += 1
        seen["annotated"] += int(f.result.by_label().get(f.label) is not None)
        if f.kept and f.bin is not None:
            seen["kept"] += 1
            hist[f.bin[0], f.bin[1]] += 1
        try:
            if publish_frame is not None:
                publish_frame(f)
                seen["published"] += 1
            say(f.label)
        except Exception as exc:  # noqa: BLE001 - the bag misses a frame; the learning goes on
            log.warning("publishing a collection frame failed: %s", exc)

    def on_part(d) -> None:
        seen["done"] = d.get("k", 0)
        progress.update(f"surprise part {d['part']}: {d['kept']} kept of {d['frames']} frames, coverage "
                        f"{100 * d['coverage']:.0f} % ({d['stopped']})", part=d["part"])
        try:
            say(d["label"], d["stopped"] or "done")
        except Exception as exc:  # noqa: BLE001
            log.warning("publishing the collection's progress failed: %s", exc)
        if _stopping(supervisor):
            raise _Interrupted("interrupted (SIGINT/SIGTERM) during the surprise part's collection")

    progress.status(f"the surprise part {parts} on the rotating stage (the cell waits)")
    try:
        c = collect_product(product, Path(P.collect_cache).expanduser(), run_dir / "surprise",
                            max_parts=max(len(parts), 1), budget_s=P.collect_budget_s,
                            max_frames=P.surprise_max_frames, parts=parts, on_frame=on_frame, progress=on_part,
                            reuse=P.surprise_reuse)
    except _Interrupted:
        raise
    except Exception as exc:  # noqa: BLE001 - the part is looked for with the detector as it is
        info["error"] = f"collection failed: {type(exc).__name__}: {exc}"
        report.notes.append(f"surprise part not learned: {info['error']}")
        progress.note(info["error"])
        return None
    info["collected_s"] = round(time.monotonic() - t_arrival, 1)
    info["collection"] = {"dataset": c["dataset"], "cached": c["cached"], "images": c["images"],
                          "frames": c.get("frames"), "published_frames": seen["published"],
                          "seconds": c["seconds"], "charts": c["charts"],
                          "parts": [{k: d[k] for k in ("part", "frames", "kept", "coverage", "stopped")}
                                    for d in c["parts"]]}
    took = "from the cache" if c["cached"] else f"{c['seconds']:.0f} s"
    progress.note(f"surprise part collected: {c['images']} kept frames of {parts} ({took}); the detector is fine-tuned "
                  f"for it (budget {fmt_duration(P.surprise_budget_s)}) while the steps go on")
    old = report.coverage.get("dataset") if not report.coverage.get("error") else None
    learning = _SurpriseLearning(parts, product.name, c["dataset"], old, spec.product, detector, link, P, run_dir,
                                 info, t_arrival, progress, supervisor, phase)
    learning.poll()
    return learning


class _SurpriseLearning:
    """The tray detector fine-tuned for the surprise part (arcell.learning.tray_adapt.ensure_finetuned in a
    child process, from the checkpoint the detector node serves, once that one is trained). The locator calls
    :meth:`before_look` before every look: the fine-tuned checkpoint is handed to the detector node
    (SetParameters ``checkpoint``: the node loads it before it accepts it) as soon as it is written, and a look
    at the new part waits for that. ``info`` (report.surprise['learning']) gets the times from the part's
    arrival: collected_s (by the caller), trained_s, served_s, detected_s, picked_s."""

    def __init__(self, parts, variant: str, dataset: str, old_dataset: str | None, old_product: str, detector,
                 link, P, run_dir: Path, info: dict, t_arrival: float, progress: Progress, supervisor, phase):
        self.parts, self.variant, self.dataset, self.old_dataset = set(parts), variant, dataset, old_dataset
        self.old_product, self.detector, self.link, self.P, self.run_dir = old_product, detector, link, P, run_dir
        self.info, self.t0, self.progress, self.supervisor, self.phase = info, t_arrival, progress, supervisor, phase
        self.job = self.watch = None
        self.served = False
        self.failed = False
        self._restarts = 0  # detector node restarts seen when the fine-tune was served

    def _since(self, t: float | None = None) -> float:
        return round((time.monotonic() if t is None else t) - self.t0, 1)

    def _base_ready(self) -> bool:
        d = self.detector
        return d.resolved or d.job is None or d.job.done()

    def _detector_restarts(self) -> int:
        """How often the supervisor saw the detector node die (it restarts it with the base checkpoint)."""
        events = getattr(self.supervisor, "events", None)
        try:
            return sum(1 for f in events.faults() if f.get("node") == "detector") if events is not None else 0
        except Exception:  # noqa: BLE001 - no fault record: nothing to redo
            return 0

    def poll(self) -> None:
        """Start the fine-tune once the base detector is there; serve its checkpoint once it is written (and
        again to a detector node restarted since)."""
        if self.served and self._detector_restarts() > self._restarts:
            try:
                if not self.link.set_params("detector", timeout=30.0, checkpoint=str(self.job.path)):
                    self._restarts = self._detector_restarts()
                    self.info["served_again"] = self.info.get("served_again", 0) + 1
            except Exception as exc:  # noqa: BLE001 - not up yet: the next look tries again
                log.warning("the restarted detector node did not take the fine-tuned checkpoint yet: %s", exc)
        if self.failed or self.served:
            return
        if self.job is None and self._base_ready():
            self._start(self.detector.get())
        if self.job is not None and self.job.done():
            self._serve()

    def _start(self, base) -> None:
        from arcell.learning import tray

        if base is None:
            self._fail("no tray detector to fine-tune")
            return
        (self.run_dir / "logs").mkdir(parents=True, exist_ok=True)
        self.info.update(base_checkpoint=str(base), old_dataset=self.old_dataset, started_s=self._since())
        # nice 0: the new part's pick waits for this, so it comes before the cell's other steps
        self.job = tray.TrainingJob(self.variant, self.P.detector_cache, budget_s=self.P.surprise_budget_s,
                                    log_file=self.run_dir / "logs" / "surprise_detector.log", nice=0,
                                    dataset=self.dataset, method=self.P.detector_adapt,
                                    finetune={"base": str(base), "new_parts": sorted(self.parts),
                                              "old_dataset": self.old_dataset, "old_product": self.old_product,
                                              "precision": self.P.surprise_precision,
                                              "new_share": self.P.surprise_new_share, "reuse": self.P.surprise_reuse})
        self.watch = _DetectorWatch(self.job, self.progress).start()

    def _fail(self, why: str) -> None:
        self.failed = True
        self.info["error"] = why
        self.progress.note(f"the surprise part is looked for with the detector as it is: {why}", phase="detector")

    def _serve(self) -> None:
        from arcell.learning import tray

        self.info["trained_s"] = self._since(getattr(self.job, "done_at", None))
        if self.job.path is None:
            self._fail(f"the fine-tune failed: {self.job.error}")
            return
        path = self.job.path
        try:
            meta = tray.load_tray(path).meta
            rejected = self.link.set_params("detector", timeout=30.0, checkpoint=str(path))
        except Exception as exc:  # noqa: BLE001 - the node keeps its detector; the report says why
            rejected = [f"{type(exc).__name__}: {exc}"]
            meta = {}
        if rejected:
            self._fail(f"the detector node did not take {path.name}: {rejected}")
            return
        self.served = True
        self._restarts = self._detector_restarts()
        self.info.update(served_s=self._since(), checkpoint=str(path), **_finetune_figures(meta))
        self.progress.status(f"the detector node serves the detector fine-tuned for {sorted(self.parts)}")
        self.progress.note(f"the detector node serves the tray detector fine-tuned for {sorted(self.parts)} "
                           f"({self.info['trained_s']:.0f} s after it arrived; {self.info.get('steps')} steps, "
                           f"{self.info.get('precision')})", phase="detector")

    def before_look(self, part_id: str) -> None:
        """Before a look: serve the fine-tune if it is done; for the new part, wait for it."""
        self.poll()
        if part_id not in self.parts or self.served or self.failed:
            return
        with self.phase("surprise_learn", f"the pick of {part_id} waits for the detector fine-tuned for it"):
            _cell_pace(self.link, self.P, False, self.progress)
            try:
                self.progress.status(f"picking {part_id} held: the detector is being fine-tuned for it")
                while not (self.served or self.failed):
                    if _stopping(self.supervisor):
                        raise _Interrupted("interrupted (SIGINT/SIGTERM) while the surprise part was learned")
                    if self.job is None:
                        self._start(self.detector.get())  # waits for the base detector's training
                    self.poll()
                    time.sleep(0.5)
            finally:
                _cell_pace(self.link, self.P, True, self.progress)

    def looked(self, part_id: str, found: bool) -> None:
        if part_id in self.parts and found and "detected_s" not in self.info:
            self.info["detected_s"] = self._since()
            self.info["detected_with"] = "fine-tuned" if self.served else "the detector as it was"

    def picked(self, part_id: str) -> None:
        if part_id in self.parts and "picked_s" not in self.info:
            self.info["picked_s"] = self._since()

    def finish(self, cancel: bool = False) -> None:
        """The run ends: a fine-tune still running is stopped (nothing waits for it any more)."""
        if self.watch is not None:
            self.watch.stop()
        if self.job is not None and not self.job.done():
            self.job.cancel()
            self.info.setdefault("note", "the run ended before the fine-tune" + (" (aborted)" if cancel else ""))


def _finetune_figures(meta: dict) -> dict:
    """What the report says of a fine-tuned tray detector: source, set size, steps, time, precision path."""
    import torch

    try:
        capability = torch.backends.cpu.get_cpu_capability()
    except (AttributeError, RuntimeError):
        capability = None
    return {"training_source": meta.get("training_source"), "finetuned_from": meta.get("finetuned_from"),
            "set": {k: meta.get(k) for k in ("new_cutouts", "old_cutouts", "new_parts", "new_share", "frames",
                                                 "old_dataset", "dataset")},
            "steps": meta.get("steps"), "training_s": round(float(meta.get("seconds") or 0.0), 1),
            "prep_s": round(float(meta.get("render_s") or 0.0), 1), "precision": meta.get("precision"),
            "cpu_capability": capability}


class _FrameGrabber:
    """A rendered view of the jig after each step (the cell's snapshot command), as PNGs in the run folder.

    The overhead camera's own frames are in the bag; its view of the jig is mostly the arm's.
    """

    def __init__(self, link, run_dir: Path):
        self.link = link
        self.dir = run_dir / "frames"
        self.dir.mkdir(parents=True, exist_ok=True)

    def grab(self, name: str) -> str | None:
        import base64

        try:
            png = base64.b64decode(self.link.cmd("snapshot")["png_b64"])
        except Exception as exc:  # noqa: BLE001 - a missing picture must not stop the run
            log.warning("snapshot failed: %s", exc)
            return None
        path = self.dir / f"{name}.png"
        path.write_bytes(png)
        return str(path.relative_to(self.dir.parent))


class _NodeLocator:
    """The executor's Locate over the detector node (arcell.cell.executor.Locate).

    A look takes the detector node's detections (arcell.detections/1 via GraphLink.detections_after) of the
    first overhead frame stamped after the look began: the part was presented by then. While the node is
    down (a crash, --chaos) the pick is held until it answers again (at most ``detection_wait_s``; then
    the look counts as a miss). The keypoint nearest the presented slot, projected at the part's height
    with the cell's camera calibration, gives its position (arcell.learning.tray.locate_presented).
    """

    def __init__(self, link, ckpt_fn, executor_ref, P, progress: Progress):
        self.link, self.ckpt_fn, self.ex, self.P, self.progress = link, ckpt_fn, executor_ref, P, progress
        self.cam = None
        self.looks: list[dict] = []  # per look: part, look, found, wait_s, detections
        self.hand_eye_looks: list[dict] = []  # per hand-eye look before a grasp: part, refined, why / iou, turn_deg
        self.shaded = None  # arcell.perception.hand_eye.ShadedTemplates, made at the first hand-eye look
        self.search_r: dict[str, float] = {}  # part -> how far from slot_xy its detection may lie (random layout)
        self.azimuth_unknown: set[str] = set()  # parts presented at any azimuth (random layout)
        self.held_s = 0.0  # the longest a look waited for the node's detections
        self.nominal: dict[str, np.ndarray] = {}  # part -> the orientation the holder presents it in (no jitter)
        self.slot_xy: dict[str, np.ndarray] = {}  # part -> the centre of the slot it was presented in
        self.learning: _SurpriseLearning | None = None  # the surprise part's fine-tune, once it arrived
        # part -> the keypoint (u, v) px of its detection: located and still in the tray (looked at ahead of a hold
        # of the camera arm, it waits there for its pick); a later look leaves those detections to their parts
        self.waiting: dict[str, list[float]] = {}
        link.watch_detections()
        link.watch_image("hand_eye")  # the look before the grasp (hand_eye)

    def _camera(self):
        if self.cam is None:
            c = self.link.cmd("camera", camera="overhead")
            fx, fy, cx, cy = c["K"]
            self.cam = (np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), np.asarray(c["pose"]))
        return self.cam

    def presentation_yaw(self, part_id: str, R_world, slot_pose) -> float:
        """The holder's turn that shows the overhead camera the part's face (arcell.learning.tray.facing_yaw):
        a thin part assembled along a horizontal axis is edge-on to the camera as assembled."""
        from arcell.learning import tray

        if not self.ex:
            return 0.0
        _K, T_cam = self._camera()
        turn = tray.facing_yaw(self.ex[0].product.part(part_id).mesh.vertices, R_world,
                               np.asarray(slot_pose)[:3, 3], T_cam[:3, 3])
        self.nominal[part_id] = rot_z(turn)[:3, :3] @ np.asarray(R_world, float)  # what the holder was told
        self.slot_xy[part_id] = np.asarray(slot_pose, float)[:2, 3].copy()  # where: the search starts there
        return turn

    def hand_eye(self, part_id: str, T_believed, fold: int, move_camera, toward_xy):
        """The hand-eye look before the grasp (arcell.perception.hand_eye.look): the camera's pose from the cell's
        kinematics, its first frame stamped after the camera arm came to rest."""
        from arcell.perception import hand_eye as he

        def camera():
            c = self.link.cmd("camera", camera="hand_eye")
            fx, fy, cx, cy = c["K"]
            return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), np.asarray(c["pose"], float)

        def image():
            return self.link.image_after("hand_eye", self.link.sim_time() + 1e-3, timeout=30.0)

        if not self.ex:
            return None, {"why": "no executor"}
        mesh = self.ex[0].product.part(part_id).mesh
        if self.shaded is None:
            self.shaded = he.ShadedTemplates()
        T, info = he.look(mesh.vertices, mesh.faces, T_believed, fold, camera, image, move_camera, toward_xy,
                          shaded=self.shaded, search_deg=180.0 if part_id in self.azimuth_unknown else 20.0)
        self.hand_eye_looks.append({"part": part_id, "refined": T is not None,
                                    **{k: info[k] for k in ("why", "iou", "turn_deg", "view") if k in info}})
        return T, info

    def presented_in_area(self, part_id: str, R_world, lo, hi) -> None:
        """``tray_layout: random``: the part lies somewhere in the box lo..hi (2,) of the tray, in its assembly
        orientation R_world turned by an unknown azimuth (the hand-eye look searches every turn)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        self.nominal[part_id] = np.asarray(R_world, float)
        self.slot_xy[part_id] = (lo + hi) / 2
        self.search_r[part_id] = float(np.linalg.norm(hi - lo)) / 2 + 0.01
        self.azimuth_unknown.add(part_id)

    def picked(self, part_id: str) -> None:
        """The executor holds the part (its grasp closed on it)."""
        self.waiting.pop(part_id, None)
        if self.learning is not None:
            self.learning.picked(part_id)

    def turned(self, part_id: str, angle: float) -> None:
        """The holder turned the part by ``angle`` rad about the vertical (the executor's second look)."""
        if part_id in self.nominal:
            self.nominal[part_id] = rot_z(angle)[:3, :3] @ self.nominal[part_id]

    def __call__(self, part_id: str, slot: int, T_tray, look: int = 0):
        from arcell.learning import tray

        rec = {"part": part_id, "look": look, "found": False}
        self.looks.append(rec)
        if self.learning is not None:  # the detector fine-tuned for the surprise part: served, or waited for
            self.learning.before_look(part_id)
        if self.ckpt_fn() is None or not self.ex:  # no detector: nothing is seen (no nominal pose either)
            rec["error"] = "no tray detector"
            return None, rec
        self._camera()
        t0 = time.monotonic()
        if look > 0:  # a new frame: one camera period on (the first look's frame was the one after presenting)
            self.link.wait_sim(1.0 / max(self.P.camera_rate_hz, 1e-3))
        t_frame = self.link.sim_time() + 1e-3
        data = self.link.detections_after(t_frame, timeout=5.0)
        if data is None:
            self.progress.status(f"picking {part_id} held: waiting for the detector node's detections")
            data = self.link.detections_after(t_frame, timeout=max(self.P.detection_wait_s - 5.0, 0.0))
        rec["wait_s"] = round(time.monotonic() - t0, 1)
        rec["t_sim"] = round(t_frame, 2)  # the frame is the first one stamped at or after this (sim s)
        self.held_s = max(self.held_s, rec["wait_s"])
        if data is None:
            rec["error"] = f"no detections from the detector node within {self.P.detection_wait_s:.0f} s"
            return None, rec
        K, T_cam = self.cam
        score = self.P.detect_score if look == 0 else self.P.second_look_score
        self.waiting.pop(part_id, None)
        dets = [d for d in tray.keypoints_from_payload(data)
                if all(math.dist(d["keypoint"], kp) > WAITING_PX for kp in self.waiting.values())]
        xy, info = locate_with_azimuth(dets, K, T_cam,
                                       self.ex[0].product.part(part_id).mesh, T_tray, self.nominal.get(part_id),
                                       score_threshold=score, search_xy=self.slot_xy.get(part_id),
                                       max_dist=self.search_r.get(part_id, 0.045),
                                       azimuth_known=part_id not in self.azimuth_unknown)
        rec.update(found=xy is not None, detections=info["candidates"], score=info.get("score"),
                   azimuth=info.get("azimuth"))
        if self.learning is not None:
            self.learning.looked(part_id, xy is not None)
        if info.get("turn_deg") is not None:
            rec["turn_deg"] = round(info["turn_deg"], 2)
        if xy is not None and info.get("keypoint") is not None:
            self.waiting[part_id] = [float(v) for v in info["keypoint"]]
        return xy, ({**rec, "R": info["R"]} if xy is not None and info.get("R") is not None else rec)


WAITING_PX = 8.0  # a detection this near (px) to that of a part waiting in the tray is that part's (it does not
# move in its holder: its box centre stays within a pixel or two from frame to frame)


def locate_with_azimuth(dets: list[dict], K, T_cam, mesh, T_tray, R_nominal, score_threshold: float,
                        search_xy=None, max_dist: float = 0.045, azimuth_known: bool = True):
    """The presented part's position and azimuth from a frame's detections: (xy | None, info with ``R`` (3, 3),
    the believed orientation, and ``azimuth``). ``R_nominal`` is the orientation the holder was told to present
    the part in (None: unknown, then T_tray's is used and info has no ``R``: the tray_yaw_truth shortcut);
    ``search_xy`` (2,) the slot's centre, where the search for the part's footprint centre starts (None:
    T_tray's, the presented one). Only T_tray's height is used otherwise (the holder's post: known).
    The azimuth is 'irrelevant' for a part radially symmetric about the vertical (a turn does not change it:
    the holder's orientation is taken), 'vision' where the detection's silhouette axis gives the turn
    (arcell.learning.tray.azimuth_from_axis), else 'nominal' (no clear axis: a hex nut, a tiny part).
    ``max_dist``: how far from the search centre the detection may lie (m); ``azimuth_known`` False (a part
    presented at any azimuth): R is R_nominal's, azimuth 'unknown' (the hand-eye look finds it)."""
    from arcell.cell.assembly import radial_symmetry
    from arcell.learning import tray

    verts = mesh.vertices
    if R_nominal is None:
        return tray.locate_presented(dets, K, T_cam, verts, T_tray, score_threshold=score_threshold)
    T_nom = np.array(T_tray, dtype=float, copy=True)
    T_nom[:3, :3] = R_nominal
    if search_xy is not None:
        T_nom = tray.pose_at_located(T_nom, verts, search_xy)
    xy, info = tray.locate_presented(dets, K, T_cam, verts, T_nom, score_threshold=score_threshold, max_dist=max_dist)
    if xy is None:
        return xy, info
    if not azimuth_known:
        return xy, {**info, "R": np.asarray(R_nominal, float), "azimuth": "unknown"}
    sym = radial_symmetry(mesh)
    if sym is not None and abs(float((np.asarray(R_nominal) @ sym[0])[2])) > 0.99:
        return xy, {**info, "R": np.asarray(R_nominal, float), "azimuth": "irrelevant"}
    turn = None
    if info.get("axis") is not None:
        turn = tray.azimuth_from_axis(info["axis"], K, T_cam, verts, tray.pose_at_located(T_nom, verts,
                                                                                          info["centre_xy"]))
    if turn is None:
        return xy, {**info, "R": np.asarray(R_nominal, float), "azimuth": "nominal"}
    T_nom[:3, :3] = rot_z(turn)[:3, :3] @ R_nominal
    xy2, info2 = tray.locate_presented(dets, K, T_cam, verts, T_nom, score_threshold=score_threshold,
                                       max_dist=max_dist)
    if xy2 is None:  # cannot happen (the same detections, a turned part): keep the first answer
        return xy, {**info, "R": np.asarray(R_nominal, float), "azimuth": "nominal"}
    return xy2, {**info2, "R": T_nom[:3, :3].copy(), "azimuth": "vision", "turn_deg": float(np.degrees(turn))}


def _detection_figures(steps, locator, ckpt) -> dict:
    """report.json's detection figures: presentations, detected on the first look, on the second, fallbacks
    (picks at a pose no detection gave: the ``tray_truth`` shortcut), location error vs the presented pose
    (scoring only), azimuth, the training source."""
    looked = [s for s in steps if s.looks]
    errs = np.array([s.detection_error_mm for s in looked if s.detected and s.detection_error_mm is not None])
    out = {
        "presentations": len(looked),
        "detected_first_look": sum(1 for s in looked if s.detected and s.looks == 1),
        "detected_second_look": sum(1 for s in looked if s.detected and s.looks == 2),
        "undetected": sum(1 for s in looked if not s.detected),
        "fallbacks": sum(1 for s in steps if any(k.startswith("tray_truth:") for k in s.shortcuts)),
        "location_error_mm": None if not errs.size else {
            "mean": round(float(errs.mean()), 2), "median": round(float(np.median(errs)), 2),
            "max": round(float(errs.max()), 2)},
        "azimuth": _azimuth_figures(looked),
        **_training_figures(ckpt),
        "via": "detector node (/perception/detections)" if locator is not None else "none (use_detector: false)",
    }
    if looked:
        out["detected_first_look_rate"] = round(out["detected_first_look"] / len(looked), 3)
    if locator is not None:
        out["longest_hold_s"] = locator.held_s
        out["looks"] = locator.looks
        out["hand_eye_looks"] = locator.hand_eye_looks
    return out


AZIMUTH_TOLERANCE_DEG = 2.0  # the cell's angle tolerance (ExecParams.tolerance_deg): the grasp's in-hand pose is
# the planned one (the skill path), so the pick's azimuth error is the part's at its seat, modulo its symmetry


def _azimuth_figures(looked) -> dict:
    """report.json's azimuth figures: how each detected presentation's azimuth was found (hand_eye: the hand-eye
    look before the grasp; vision: the overhead silhouette's axis; nominal: the holder's, nothing saw it;
    irrelevant: symmetric about the vertical, needs none; unknown: presented at any azimuth (tray_layout random)
    and not refined; truth: the tray_yaw_truth shortcut), its error against
    the presented pose modulo the part's symmetry about the vertical (``azimuth_fold``; scoring only), the share
    within the tolerance of those that need one, and every such presentation."""
    det = [s for s in looked if s.detected]
    by = {k: sum(1 for s in det if (s.azimuth or "truth") == k)
          for k in ("hand_eye", "vision", "nominal", "unknown", "irrelevant", "truth")}
    need = [s for s in det if s.azimuth_error_deg is not None]
    errs = np.abs([s.azimuth_error_deg for s in need])
    out = {"presentations": len(det), **by, "tolerance_deg": AZIMUTH_TOLERANCE_DEG,
           "tolerance": "the cell's angle tolerance, modulo 360/k for a part the same every 360/k degrees about the "
                        "vertical; none for a part symmetric about it",
           "needing_azimuth": len(need), "error_deg": None}
    if errs.size:
        out["error_deg"] = {"mean": round(float(errs.mean()), 2), "max": round(float(errs.max()), 2)}
        out["within_tolerance"] = round(float(np.mean(errs <= AZIMUTH_TOLERANCE_DEG)), 3)
        out["within_5_deg"] = round(float(np.mean(errs <= 5.0)), 3)
        for k in ("hand_eye", "vision"):
            e = np.abs([s.azimuth_error_deg for s in need if s.azimuth == k])
            if e.size:
                out[f"{k}_error_deg"] = {"mean": round(float(e.mean()), 2), "max": round(float(e.max()), 2)}
        out["per_presentation"] = [
            {"part": s.part, "fold": s.azimuth_fold, "azimuth": s.azimuth, "error_deg": round(s.azimuth_error_deg, 2),
             **({"hand_eye": s.hand_eye.get("why", "refined")} if s.hand_eye else {})} for s in need]
    picks = np.array([s.pick_error_mm for s in det if s.pick_error_mm is not None])
    if picks.size:
        out["pick_position_error_mm"] = {"mean": round(float(picks.mean()), 2), "max": round(float(picks.max()), 2)}
    return out


def _collect(product: str, report: rpt.RunReport, run_dir: Path, P, supervisor,
             progress: Progress | None = None) -> None:
    """The collection phase (arcell.cell.collect_phase): a failure is a note, never the end of the run."""
    from arcell.cell.collect_phase import collect_product

    progress = progress or Progress(heartbeat_s=0)

    t0 = time.monotonic()
    progress.status("collecting the first part (or reading the cache)")

    def on_part(d):
        k, n = d.get("k", 0), d.get("n", 0)
        left = eta(k, n, time.monotonic() - t0)
        progress.update(f"part {k}/{n} {d['part']}: {d['kept']} kept of {d['frames']} frames, coverage "
                        f"{100 * d['coverage']:.0f} %{'; ETA ' + fmt_duration(left) if k < n else ''}",
                        part=d["part"], k=k, n=n, eta_s=None if left is None else round(left, 1))
        progress.status(f"collecting part {k + 1}/{n}" if k < n else "writing the COCO set and the radar charts")
        if _stopping(supervisor):
            raise _Interrupted("interrupted (SIGINT/SIGTERM) during the collection")

    try:
        report.coverage = collect_product(product, Path(P.collect_cache).expanduser(), run_dir,
                                          max_parts=P.collect_max_parts, budget_s=P.collect_budget_s,
                                          progress=on_part)
    except _Interrupted:
        raise
    except Exception as exc:  # noqa: BLE001 - the run goes on without a collection
        report.coverage = {"error": f"{type(exc).__name__}: {exc}"}
        report.notes.append(f"collection failed: {report.coverage['error']}")
        return
    c = report.coverage
    progress.note(f"collection {'from the cache' if c['cached'] else 'done'}: {c['images']} images of "
                  f"{len(c['parts'])} parts, coverage {100 * c['coverage']:.0f} %, {c['dataset']}")


class _CachedDetector:
    """A TrainingJob stand-in for a detector that is in the cache already."""

    def __init__(self, path: Path):
        self.path = path
        self.last: dict = {}

    def poll(self) -> list[dict]:
        return []

    def done(self) -> bool:
        return True

    def cancel(self) -> None:
        pass


def _training_figures(ckpt) -> dict:
    """The detector's training source (``collection`` / ``adapted:<method>`` / ``simulator``), set size and
    time, from its checkpoint."""
    if ckpt is None:
        return {"training_source": None}
    from arcell.learning import tray

    try:
        meta = tray.load_tray(ckpt).meta
    except Exception as exc:  # noqa: BLE001 - the figures say why they are missing
        return {"training_source": None, "training_error": str(exc)}
    out = {"training_source": meta.get("training_source", "simulator"),
           "training_set": {k: meta[k] for k in ("dataset", "cutouts", "collected_parts", "frames") if k in meta},
           "training_steps": meta.get("steps"), "training_s": round(float(meta.get("seconds", 0.0)), 1),
           "training_bf16": meta.get("bf16")}
    return out


def _detector_path(product_name: str, P, product=None) -> Path:
    """Where the product's tray detector is (or will be, once trained) in the cache: trained from the
    collection (its COCO folder is known before it is collected) or from simulator renders."""
    from arcell.learning import tray
    from arcell.products import load_product

    product = product or load_product(product_name)
    if P.detector_training == "simulator":
        return tray.cached_path(product, P.detector_cache, budget_s=P.detector_budget_s)
    from arcell.cell.collect_phase import dataset_folder
    from arcell.learning import tray_adapt

    folder = dataset_folder(product, Path(P.collect_cache).expanduser(), max_parts=P.collect_max_parts)
    return tray_adapt.cached_path(product, folder, P.detector_cache, P.detector_adapt,
                                  tray.TrayConfig(budget_s=float(P.detector_budget_s)))


def _begin_detector(started: tuple, report: rpt.RunReport, progress: Progress, P):
    """Report what _start_detector said and watch the training's progress: (job, watch)."""
    job, why = started
    report.detection.update(cached=isinstance(job, _CachedDetector) if job is not None else None)
    if why:
        progress.note(why, phase="detector")
    if job is None:
        report.detection.update(active=False, note=why)
        report.notes.append(why)
    return job, _DetectorWatch(job, progress).start()


def _start_detector(product_name: str, run_dir: Path, P, dataset: str | None = None) -> tuple:
    """(the tray detector: cached, or a TrainingJob training it in a child process from now on, or None;
    what to say about it). With ``dataset`` (the collection) it is trained from that, adapted to the tray
    scene by ``P.detector_adapt``, else from simulator renders."""
    try:
        from arcell.learning import tray
        from arcell.products import load_product

        product = load_product(product_name)
        path = _detector_path(product_name, P, product)
        source = "simulator renders" if dataset is None else f"the collection, adapted ({P.detector_adapt})"
        if path.is_file():
            try:
                tray.load_tray(path)
                return _CachedDetector(path), f"tray detector ({source}) from the cache: {path}"
            except tray.CheckpointError as exc:
                log.warning("cached tray detector unusable (%s); training again", exc)
        (run_dir / "logs").mkdir(parents=True, exist_ok=True)
        job = tray.TrainingJob(product_name, P.detector_cache, budget_s=P.detector_budget_s,
                               log_file=run_dir / "logs" / "tray_detector.log", nice=P.detector_nice,
                               dataset=dataset, method=P.detector_adapt)
        return job, (f"no cached tray detector for {product_name}: training one from {source} (about "
                     f"{fmt_duration(P.detector_budget_s)}) while the run goes on; its log: logs/tray_detector.log")
    except Exception as exc:  # noqa: BLE001 - the run goes on with nominal tray poses
        return None, f"tray detector unavailable: {type(exc).__name__}: {exc}"


class _Detector:
    """The tray detector's checkpoint, resolved once: at once when it is ready, else at the first pick
    (the cell idles meanwhile: see ScenarioParams.idle_cell)."""

    def __init__(self, job, report: rpt.RunReport, progress: Progress, supervisor, phase, link=None, P=None):
        self.job, self.report, self.progress, self.supervisor, self.phase = job, report, progress, supervisor, phase
        self.link, self.P = link, P
        self.resolved = job is None
        self.ckpt = None

    def get(self):
        if not self.resolved:
            if self.job.done():
                self.ckpt = _setup_detector(self.job, self.report, self.progress, self.supervisor)
            else:
                with self.phase("perception", "waiting for the tray detector's training"):
                    if self.link is not None:
                        _cell_pace(self.link, self.P, False, self.progress)
                    try:
                        self.ckpt = _setup_detector(self.job, self.report, self.progress, self.supervisor)
                    finally:
                        if self.link is not None:
                            _cell_pace(self.link, self.P, True, self.progress)
            self.resolved = True
        return self.ckpt


class _DetectorWatch:
    """Says the training's progress as '[detector]' lines (at most every ``every_s``) whatever phase runs."""

    def __init__(self, job, progress: Progress, every_s: float = 5.0, period_s: float = 0.5):
        self.job, self.progress, self.every_s, self.period_s = job, progress, every_s, period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="detector-watch", daemon=True)

    def start(self) -> _DetectorWatch:
        if self.job is not None and not isinstance(self.job, _CachedDetector):
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        try:
            self._watch()
        except Exception as exc:  # noqa: BLE001 - progress lines must never end the run
            log.warning("the tray detector's progress is not shown any more: %s", exc)

    def _watch(self) -> None:
        shown, shown_d = 0.0, None
        while not self._stop.wait(self.period_s):
            done = self.job.done()
            d = self.job.last
            if d and d is not shown_d and (done or time.monotonic() - shown >= self.every_s):
                shown, shown_d = time.monotonic(), d
                self.progress.update(_training_line(d, done), phase="detector", stage=d.get("phase"),
                                     **{k: d[k] for k in ("step", "frames", "loss") if k in d})
            if done:
                return


def _training_line(d: dict, done: bool = False) -> str:
    def of(t, budget):  # past the budget: the minimum frames / steps are not done yet
        return f"{fmt_duration(t)} of {fmt_duration(budget)}" if t <= budget + 0.5 else \
            f"{fmt_duration(t)} (budget {fmt_duration(budget)}, going on to the minimum)"

    if d.get("phase") == "render":
        return f"rendering training frames: {int(d['frames'])} (at least {int(d['min_frames'])}), {of(d['t'], d['budget_s'])}"
    return (f"{'trained' if done else 'training'}: step {int(d['step'])} (at least {int(d['min_steps'])}), "
            f"{of(d['train_s'], d['budget_s'])}, loss {d['loss']:.3f}")


def _setup_detector(job, report: rpt.RunReport, progress: Progress, supervisor):
    """The tray detector's checkpoint (waits for the training when it is not done yet; None: unavailable)."""
    if job is None:
        return None
    t0 = time.monotonic()
    try:
        if not job.done():
            progress.status("waiting for the tray detector's training")
        while not job.done():
            if _stopping(supervisor):
                raise _Interrupted("interrupted (SIGINT/SIGTERM) while the tray detector trained")
            time.sleep(0.5)
        if job.path is None:
            raise RuntimeError(job.error or "no checkpoint")
        ckpt = job.path
        report.detection.update(active=True, checkpoint=str(ckpt), ready_s=round(time.monotonic() - t0, 1),
                                classes="one generic 'part' class: the cell knows which part it presented")
        if job.last:
            report.detection.update(training={k: (round(v, 3) if isinstance(v, float) else v)
                                              for k, v in job.last.items()})
        progress.note(f"tray detector ready: {ckpt.name}", phase="detector")
        return ckpt
    except _Interrupted:
        raise
    except Exception as exc:  # noqa: BLE001 - the run goes on with nominal tray poses
        report.detection.update(active=False, note=f"tray detector unavailable: {type(exc).__name__}: {exc}")
        report.notes.append(report.detection["note"])
        progress.note(report.detection["note"], phase="detector")
        return None


def _faults(supervisor, report: rpt.RunReport) -> None:
    for f in supervisor.events.faults():
        report.faults.append(rpt.Fault(node=f["node"], signal=str(f.get("signal") or f.get("returncode")),
                                       at_s=float(f.get("t") or 0.0), recovered=f.get("recovery_s") is not None,
                                       recovery_s=f.get("recovery_s")))


def _bag_check(report: rpt.RunReport) -> None:
    if not report.bag or not Path(report.bag).exists():
        return
    try:
        from arcell.recording.bag import ReadReport, read_bag

        counts: dict[str, int] = {}
        rr = ReadReport()
        for m in read_bag(report.bag, rr):
            counts[m.topic] = counts.get(m.topic, 0) + 1
        report.notes.append(f"bag readable: {sum(counts.values())} messages on {len(counts)} topics")
        report.bag_messages = counts
    except Exception as exc:  # noqa: BLE001
        report.notes.append(f"bag check failed: {type(exc).__name__}: {exc}")


def _plots(report: rpt.RunReport, run_dir: Path) -> None:
    plan = report.plans.get("initial")
    if not plan or not plan.get("pareto"):
        return
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(4, 3))
        for key, mark in (("initial", "o"), ("after_surprise", "x")):
            pl = report.plans.get(key)
            if pl and pl.get("pareto"):
                ax.scatter([s["A"] for s in pl["pareto"]], [s["C"] for s in pl["pareto"]], marker=mark, label=key)
        ax.set_xlabel("fitness A (Eq 3.3)")
        ax.set_ylabel("fitness C (Eq 3.5)")
        ax.set_title("Pareto front")
        ax.legend()
        fig.tight_layout()
        fig.savefig(run_dir / "pareto.png", dpi=100)
        plt.close(fig)
        report.images["Pareto front (NSGA-II)"] = "pareto.png"
    except Exception as exc:  # noqa: BLE001
        report.notes.append(f"pareto plot failed: {exc}")
