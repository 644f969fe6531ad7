"""Pace (issue 19): a time-budgeted training on a contended CPU drops to one thread, throttles its
renderer and shrinks its batch, in that order; a quiet CPU and a --steps run change nothing. Fed with
measured-looking numbers, no clock; and the renderer's frame allowance, in a real worker process."""

from __future__ import annotations

import time

import numpy as np
import pytest

from arcell.learning.pace import Pace

BUDGET = 720.0


def feed(pace: Pace, steps: int, wall: float, share: float, start: int = 0, elapsed0: float = 0.0):
    acted = []
    for i in range(steps):
        step = start + i + 1
        acted += pace.observe(step, wall, wall * share * pace.threads, elapsed0 + step * wall, BUDGET)
    return acted


def test_a_quiet_cpu_changes_nothing():
    pace = Pace(threads=2, batch=12, min_batch=6, renderer=True)
    # 0.9 of two threads' time, 1.2 s a step: 600 projected steps
    assert feed(pace, 200, 1.2, 0.9) == [] and pace.threads == 2 and pace.batch == 12 and not pace.throttled


def test_contention_threads_then_renderer_then_batch():
    pace = Pace(threads=2, batch=12, min_batch=6, renderer=True, window=8, skip=3)
    first = feed(pace, 3 + 8, 3.0, 0.3)  # the first window after the skipped steps
    assert [a["what"] for a in first] == ["threads"] and pace.threads == 1
    assert first[0]["share"] == pytest.approx(0.3) and first[0]["step_s"] == pytest.approx(3.0)
    second = feed(pace, 8, 3.0, 0.3, start=11, elapsed0=0.0)
    assert [a["what"] for a in second] == ["throttle"] and pace.throttled and second[0]["value"] == pace.frames_per_step
    # still 3 s a step: 27 + (720 - 81) / 3 = 240 projected steps < 400 -> the batch shrinks towards
    # 12 * (240 - 27) / (400 - 27) = 6.9 -> 6 (min_batch)
    third = feed(pace, 8, 3.0, 0.3, start=19)
    assert [a["what"] for a in third] == ["batch"] and pace.batch == 6 == third[0]["value"]
    assert third[0]["projected_steps"] == 240
    assert feed(pace, 40, 3.0, 0.3, start=27) == []  # nothing left to do: the batch stays at min_batch
    assert [a["what"] for a in pace.actions] == ["threads", "throttle", "batch"]


def test_batch_shrinks_by_what_the_projection_needs():
    pace = Pace(threads=1, batch=12, min_batch=2, renderer=False, window=4, skip=0)
    # enough CPU (share 0.95) but slow steps: 4 + (720 - 8) / 2 = 360 projected < 400
    acted = feed(pace, 4, 2.0, 0.95)
    assert [a["what"] for a in acted] == ["batch"]
    assert pace.batch == int(12 * (360 - 4) / (400 - 4)) == 10
    # no renderer, one thread: contention alone has nothing to act on
    pace2 = Pace(threads=1, batch=12, min_batch=6, renderer=False, window=4, skip=0)
    assert feed(pace2, 4, 1.0, 0.2) == []


def test_no_time_budget_never_shrinks_the_batch():
    pace = Pace(threads=1, batch=12, min_batch=6, renderer=False, window=4, skip=0)
    for step in range(1, 40):
        assert pace.observe(step, 5.0, 5.0, step * 5.0, float("inf")) == []
    assert pace.batch == 12


def test_pace_rejects_nonsense():
    with pytest.raises(ValueError):
        Pace(threads=0, batch=12, min_batch=6, renderer=True)
    with pytest.raises(ValueError):
        Pace(threads=1, batch=4, min_batch=6, renderer=True)


def test_allowance_counts_frames():
    import multiprocessing as mp

    from arcell.learning.data import _take

    v = mp.get_context("spawn").Value("i", -1)
    assert all(_take(v) for _ in range(5)) and v.value == -1  # unlimited
    v.value = 2
    assert [_take(v) for _ in range(3)] == [True, True, False] and v.value == 0


def test_throttled_renderer_renders_only_what_is_granted():
    from arcell.learning.data import SimSource

    with SimSource(["PB-A", "C-A"], workers=1, capacity=64, seed=4, warm=1,
                   scene={"width": 160, "height": 120, "max_objects": 1, "distractors": 0}) as src:
        src.throttle(2)

        def settle(quiet_s: float = 1.5, limit_s: float = 60.0) -> int:
            """Move frames in until none has arrived for quiet_s; the count moved."""
            n, last, t0 = 0, time.monotonic(), time.monotonic()
            while time.monotonic() - last < quiet_s and time.monotonic() - t0 < limit_s:
                got = src.refresh(block=0.1)
                if got:
                    n, last = n + got, time.monotonic()
            return n

        settle()  # frames rendered before the throttle (at most the one in progress and the queue's)
        granted = []
        for _ in range(3):
            src.allow()
            granted.append(settle())
            assert granted[-1] <= 2, f"{granted[-1]} frames for an allowance of 2"
        assert sum(granted) >= 2  # and the grants are rendered
        src.allow(1)
        src.allow(1)
        assert settle() <= 2
        src.throttle(None)  # flat out again
        deadline = time.monotonic() + 60.0
        got = 0
        while got < 3 and time.monotonic() < deadline:
            got += src.refresh(block=0.2)
        assert got >= 3
        assert src.sample(np.random.default_rng(0))["rgb"].shape == (120, 160, 3)


def test_a_time_budgeted_training_applies_what_pace_decides(tmp_path, monkeypatch):
    """The loop applies the decisions: a Pace that always finds the CPU contended (busy > 1) takes the
    trainer to one thread and to min_batch; the history and the checkpoint record it. A 60 min budget
    (so Pace is on) that the progress callback ends after 6 steps: no clock decides the outcome."""
    import torch

    from arcell.learning import train as T
    from arcell.learning.checkpoint import load_checkpoint
    from arcell.learning.synth import SceneConfig, write_coco

    cfg = SceneConfig(width=160, height=120, min_objects=1, max_objects=2, distractors=0, classes=("PB-A", "C-A"),
                      min_visible_px=10)
    ds = write_coco(tmp_path / "set", 4, seed=3, config=cfg).parent

    class Contended(T.Pace):
        def __init__(self, **kw):
            super().__init__(**{**kw, "busy": 2.0, "window": 2, "skip": 0, "min_steps": 10**6})

    monkeypatch.setattr(T, "Pace", Contended)
    threads = torch.get_num_threads()
    try:
        out = tmp_path / "p.pt"
        summary = T.train(ds, out, T.TrainConfig(minutes=60, batch=4, width=4, orientation_width=4,
                                                 orientation_batch=4, device="cpu", threads=2, seed=1),
                          progress=lambda r: r["step"] >= 6)
        now = torch.get_num_threads()
    finally:
        torch.set_num_threads(threads)
    assert summary["steps"] == 6
    whats = [a["what"] for a in summary["pace"]]
    assert whats[0] == "threads" and now == 1 and "throttle" not in whats  # no renderer: a dataset run
    hist = load_checkpoint(out)["history"]
    assert hist[0]["batch"] == 4 and hist[-1]["batch"] == 2  # min_batch = batch // 2
    assert [a["what"] for a in load_checkpoint(out)["pace"]] == whats
