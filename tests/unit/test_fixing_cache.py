"""The jig planner's fixing-plan cache: keyed by what a plan is planned from, written and read back."""

from __future__ import annotations

import dataclasses

from arcell.fixing.service import (
    JigPlannerParams,
    cache_file,
    load_fixing,
    request_from_assembly_plan,
    save_fixing,
)


def _payload(order, directions, **extra) -> dict:
    return {"product": "motor_plate_bolts", "order": list(order), "directions": list(directions),
            "timing_s": {"total": 1.0}, **extra}


def test_the_key_is_the_request_the_parameters_and_nothing_else(tmp_path):
    p = JigPlannerParams(plan_cache_dir=str(tmp_path))
    req = request_from_assembly_plan(_payload(["plate", "bolts", "motor"], ["-z", "-z", "+z"]))
    again = request_from_assembly_plan(_payload(["plate", "bolts", "motor"], ["-z", "-z", "+z"],
                                                timing_s={"total": 9.0}, pareto=[]))
    assert cache_file(p, req) == cache_file(p, again)  # a replan with the same order: the same plan
    other = request_from_assembly_plan(_payload(["motor", "plate", "bolts"], ["+z", "-z", "-z"]))
    assert cache_file(p, other) != cache_file(p, req)
    assert cache_file(dataclasses.replace(p, natural_up="none"), req) != cache_file(p, req)
    assert cache_file(dataclasses.replace(p, plan_cache_dir=""), req) is None


def test_a_kept_plan_reads_back_and_a_broken_file_reads_as_none(tmp_path):
    p = JigPlannerParams(plan_cache_dir=str(tmp_path))
    req = request_from_assembly_plan(_payload(["plate", "bolts"], ["-z", "-z"]))
    assert load_fixing(p, req) is None
    data = {"product": "motor_plate_bolts", "steps": [], "sequence": ["plate", "bolts"]}
    assert save_fixing(p, req, data) == cache_file(p, req)
    assert load_fixing(p, req) == data
    cache_file(p, req).write_text("{not json")
    assert load_fixing(p, req) is None
