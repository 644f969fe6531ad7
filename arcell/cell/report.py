"""The run report of the whole-cell scenario: JSON for machines, one self-contained HTML page for people."""

from __future__ import annotations

import base64
import html
import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

REPORT_VERSION = 1
# The precision the cell measures: 0.01 mm, 0.01 deg, 0.1 s. report.json, report.html and the console
# give no more digits than that (the raw figures stay in the records while the run goes on).
MM_DIGITS, DEG_DIGITS, S_DIGITS = 2, 2, 1
_STEP_DIGITS = {"position_error_mm": MM_DIGITS, "angle_error_deg": DEG_DIGITS, "step_position_error_mm": MM_DIGITS,
                "step_angle_error_deg": DEG_DIGITS, "detection_error_mm": MM_DIGITS, "azimuth_error_deg": DEG_DIGITS,
                "pick_error_mm": MM_DIGITS, "duration_s": S_DIGITS,
                "peak_contact_force_n": 2, "seated_depth_mm": MM_DIGITS}


def rnd(v, digits: int):
    """``v`` rounded to ``digits`` (None stays None)."""
    return None if v is None else round(float(v), digits)


@dataclass
class StepRecord:
    """One assembly step as executed."""

    index: int
    part: str
    direction: str
    arm: str
    fixed_part: str | None = None
    posture: str | None = None
    success: bool = False
    position_error_mm: float | None = None
    angle_error_deg: float | None = None
    step_position_error_mm: float | None = None  # measured right after the step (the fields above: at the end)
    step_angle_error_deg: float | None = None
    detected: bool | None = None
    detection_error_mm: float | None = None  # detected vs presented position (scoring only)
    looks: int | None = None  # detector looks at the presentation (2: the first one missed it)
    azimuth: str | None = None  # where the pick's azimuth came from: vision / nominal / irrelevant (see scenario)
    azimuth_error_deg: float | None = None  # believed vs presented azimuth (scoring only; None: irrelevant),
    # modulo the part's symmetry about the vertical
    azimuth_fold: int | None = None  # that symmetry: 0 any turn (needs no azimuth), k: the same every 360/k degrees
    hand_eye: dict | None = None  # the hand-eye look before the grasp (arcell.perception.hand_eye.refine's info)
    pick_error_mm: float | None = None  # the pick's believed vs presented position, after the hand-eye look (scoring)
    plan: str = "initial"
    jig_lost: bool = False
    arm_hold: bool = False  # the second arm held the assembly (the jig could not in this posture)
    note: str = ""
    duration_s: float = 0.0
    frame: str | None = None  # PNG file name inside the run folder
    method: str = "arm"  # 'arm': every motion of the step by the arms under physics; 'scripted': see shortcuts
    shortcuts: list[str] = field(default_factory=list)  # what the simulator did instead of the robot in this step
    peak_contact_force_n: float | None = None  # largest contact force on the part from parts / jig (not the fingers)
    # the physics insertion path (ExecParams.insertion 'skill'): the compliant skill's outcome (arcell.cell.skills:
    # 'seated', 'jammed', 'not_found', ...), the depth it measured below the planned entry, the parts the inserted
    # one touched while it failed (the contact query: what blocked it), and its mates it rests on after release
    insertion: str | None = None
    seated_depth_mm: float | None = None
    blocked_by: list[str] = field(default_factory=list)
    touching: list[str] = field(default_factory=list)


@dataclass
class Fault:
    """An injected fault and how long the cell took to recover."""

    node: str
    signal: str
    at_s: float
    recovered: bool = False
    recovery_s: float | None = None


@dataclass
class RunReport:
    product: str
    started: str
    steps: list[StepRecord] = field(default_factory=list)
    phases: dict[str, float] = field(default_factory=dict)
    plans: dict[str, Any] = field(default_factory=dict)  # "initial", "after_surprise": assembly plans
    fixing_plans: dict[str, Any] = field(default_factory=dict)
    surprise: dict[str, Any] = field(default_factory=dict)
    faults: list[Fault] = field(default_factory=list)
    detection: dict[str, Any] = field(default_factory=dict)
    coverage: dict[str, Any] = field(default_factory=dict)  # the collection phase (arcell.cell.collect_phase)
    images: dict[str, str] = field(default_factory=dict)  # caption -> PNG file name in run folder
    notes: list[str] = field(default_factory=list)
    bag: str | None = None
    bag_messages: dict[str, int] = field(default_factory=dict)  # per topic, read back after the run
    success: bool = False

    def summary(self) -> dict[str, Any]:
        ok = [s for s in self.steps if s.success]
        kinds: dict[str, int] = {}
        for s in self.steps:
            for k in s.shortcuts:
                kinds[k.split(":", 1)[0]] = kinds.get(k.split(":", 1)[0], 0) + 1
        errs = [s.position_error_mm for s in self.steps if s.position_error_mm is not None]
        angs = [s.angle_error_deg for s in self.steps if s.angle_error_deg is not None]
        return {
            "steps": len(self.steps),
            "succeeded": len(ok),
            "failed": len(self.steps) - len(ok),
            # honest counts: a step that used a simulator shortcut is 'scripted', whatever its pose error
            "arm_built": sum(1 for s in ok if s.method == "arm"),
            "scripted": sum(1 for s in self.steps if s.method != "arm"),
            "shortcuts": dict(sorted(kinds.items())),
            "max_position_error_mm": rnd(max(errs), MM_DIGITS) if errs else None,
            "max_angle_error_deg": rnd(max(angs), DEG_DIGITS) if angs else None,
            "total_s": rnd(self.phases.get("total", sum(self.phases.values())), S_DIGITS),  # "total": the whole run
        }

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for st in d["steps"]:
            for k, digits in _STEP_DIGITS.items():
                st[k] = rnd(st[k], digits)
        d["phases"] = {k: rnd(v, S_DIGITS) for k, v in d["phases"].items()}
        for f in d["faults"]:
            f["at_s"], f["recovery_s"] = rnd(f["at_s"], S_DIGITS), rnd(f["recovery_s"], 2)
        d["version"] = REPORT_VERSION
        d["summary"] = self.summary()
        return d


def _fmt(v, digits: int) -> str:
    return "?" if v is None else f"{v:.{digits}f}"


def _img_tag(run_dir: Path, name: str | None, width: int = 320) -> str:
    if not name:
        return ""
    path = run_dir / name
    if not path.exists():
        return f"<em>missing {html.escape(name)}</em>"
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<img src="data:image/png;base64,{data}" width="{width}" alt="{html.escape(name)}">'


def _plan_table(plan: dict | None) -> str:
    if not plan:
        return "<p>none</p>"
    seq = plan.get("sequence") or [{"part": p, "direction": d} for p, d in
                                   zip(plan.get("order", []), plan.get("directions", []))]
    cstd = plan.get("step_cstd") or [None] * len(seq)
    rows = "".join(
        f"<tr><td>{i + 1}</td><td>{html.escape(str(s['part']))}</td><td>{html.escape(str(s['direction']))}</td>"
        f"<td>{'' if c is None else c}</td></tr>"
        for i, (s, c) in enumerate(zip(seq, cstd))
    )
    head = (f"<p>max CSTD {plan.get('max_cstd', '?')}, fitness {html.escape(json.dumps(plan.get('fitness')))}"
            f"</p>")
    return head + f"<table><tr><th>step</th><th>part</th><th>direction</th><th>CSTD</th></tr>{rows}</table>"


def _coverage_section(run_dir: Path, cov: dict) -> str:
    """The collection phase: per part frames / kept / coverage, where the dataset is, the radar charts."""
    if not cov:
        return "<p>no collection in this run</p>"
    if cov.get("error"):
        return f"<p>collection failed: {html.escape(str(cov['error']))}</p>"
    rows = "".join(
        f"<tr class='{'ok' if p.get('coverage', 0) >= 1.0 else 'bad'}'><td>{html.escape(str(p['part']))}</td>"
        f"<td>{html.escape(', '.join(p.get('same_mesh', [])[1:]))}</td><td>{p.get('frames')}</td>"
        f"<td>{p.get('kept')}</td><td>{100 * p.get('coverage', 0):.0f}</td><td>{html.escape(str(p.get('stopped')))}"
        f"</td></tr>" for p in cov.get("parts", []))
    skipped = cov.get("skipped", {})
    skip = "; ".join(f"{k.replace('_', ' ')}: {', '.join(v)}" for k, v in skipped.items() if v)
    head = (f"<p>{cov.get('images', 0)} kept images of {len(cov.get('parts', []))} distinct parts, mean coverage "
            f"{100 * cov.get('coverage', 0):.0f} % of the (viewpoint, azimuth sector) bins; "
            f"{'from the cache' if cov.get('cached') else 'collected in this run'} "
            f"({cov.get('seconds')} s here, {cov.get('collect_s')} s to collect); COCO dataset "
            f"{html.escape(str(cov.get('dataset')))}</p>" + (f"<p>not collected: {html.escape(skip)}</p>" if skip else ""))
    charts = "".join(f"<figure>{_img_tag(run_dir, n, 720)}<figcaption>{html.escape(n)}</figcaption></figure>"
                     for n in cov.get("charts", []))
    return (head + "<table><tr><th>part</th><th>same mesh</th><th>frames</th><th>kept</th><th>coverage %</th>"
            f"<th>stopped</th></tr>{rows}</table>{charts}")


def write(report: RunReport, run_dir: str | Path) -> tuple[Path, Path]:
    """Write report.json and report.html into ``run_dir``; returns both paths."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    jpath = run_dir / "report.json"
    jpath.write_text(json.dumps(report.to_dict(), indent=2, default=str))
    s = report.summary()
    step_rows = "".join(
        "<tr class='{cls}'><td>{i}</td><td>{part}</td><td>{dir}</td><td>{arm}</td><td>{fixed}</td>"
        "<td>{ok}</td><td>{method}</td><td>{pe}</td><td>{ae}</td><td>{force}</td><td>{plan}</td><td>{note}</td>"
        "<td>{img}</td></tr>".format(
            cls="ok" if st.success else "bad", i=st.index + 1, part=html.escape(st.part),
            dir=html.escape(st.direction), arm=st.arm, fixed=html.escape(f"{st.fixed_part} / {st.posture}"),
            ok="yes" if st.success else "FAILED",
            method=html.escape(st.method) + "".join(f"<br><small>{html.escape(k)}</small>" for k in st.shortcuts),
            force="" if st.peak_contact_force_n is None else f"{st.peak_contact_force_n:.1f}",
            pe="" if st.position_error_mm is None else f"{st.position_error_mm:.2f}",
            ae="" if st.angle_error_deg is None else f"{st.angle_error_deg:.2f}",
            plan=st.plan, note=html.escape(st.note), img=_img_tag(run_dir, st.frame, 200))
        for st in report.steps
    )
    phase_rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{v:.1f}</td></tr>" for k, v in report.phases.items())
    fault_rows = "".join(
        f"<tr><td>{html.escape(f.node)}</td><td>{f.signal}</td><td>{f.at_s:.1f}</td><td>{f.recovered}</td>"
        f"<td>{'' if f.recovery_s is None else f'{f.recovery_s:.2f}'}</td></tr>" for f in report.faults
    )
    images = "".join(f"<figure>{_img_tag(run_dir, n, 420)}<figcaption>{html.escape(c)}</figcaption></figure>"
                     for c, n in report.images.items())
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in report.notes)
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>arcell run: {html.escape(report.product)}</title>
<style>body{{font-family:sans-serif;margin:2em}} table{{border-collapse:collapse;margin:1em 0}}
td,th{{border:1px solid #ccc;padding:3px 6px;font-size:13px}} tr.bad{{background:#fdd}} tr.ok{{background:#efe}}
figure{{display:inline-block;margin:0.5em}}</style></head><body>
<h1>arcell run report: {html.escape(report.product)}</h1>
<p>started {html.escape(report.started)}; {s['succeeded']}/{s['steps']} steps reached their pose;
<b>{s['arm_built']} built by the arms under physics, {s['scripted']} used simulator shortcuts (listed per step)</b>;
max position error {_fmt(s['max_position_error_mm'], MM_DIGITS)} mm, max angle error
{_fmt(s['max_angle_error_deg'], DEG_DIGITS)} deg;
total {s['total_s']} s; overall {'SUCCESS' if report.success else 'FAILED'}; bag {html.escape(str(report.bag))}</p>
<h2>Steps</h2><table><tr><th>#</th><th>part</th><th>direction</th><th>arm</th><th>fixed / posture</th>
<th>at pose</th><th>method / shortcuts</th><th>pos err mm</th><th>ang err deg</th><th>peak contact N</th><th>plan</th>
<th>note</th><th>frame</th></tr>{step_rows}</table>
<h2>Surprise part</h2><pre>{html.escape(json.dumps(report.surprise, indent=2, default=str))}</pre>
<h2>Plan before the surprise part</h2>{_plan_table(report.plans.get('initial'))}
<h2>Plan after the surprise part</h2>{_plan_table(report.plans.get('after_surprise'))}
<h2>Fixing plans</h2><pre>{html.escape(json.dumps(report.fixing_plans, indent=1, default=str)[:20000])}</pre>
<h2>Phases (s)</h2><table>{phase_rows}</table>
<h2>Faults</h2><table><tr><th>node</th><th>signal</th><th>at s</th><th>recovered</th><th>recovery s</th></tr>{fault_rows}</table>
<h2>Collection coverage (rotating stage)</h2>{_coverage_section(run_dir, report.coverage)}
<h2>Detection</h2><pre>{html.escape(json.dumps(report.detection, indent=2, default=str))}</pre>
<h2>Figures</h2>{images}
<h2>Notes</h2><ul>{notes}</ul>
</body></html>"""
    hpath = run_dir / "report.html"
    hpath.write_text(page)
    log.info("report written to %s", hpath)
    return jpath, hpath
