"""Keeping a time-budgeted training from collapsing on a contended CPU (issue 19).

A training with ``--minutes`` gets as many steps as the CPU allows. With a second CPU-bound job beside
it, torch's intra-op threads wait for each other on a core the other job holds, and the simulator's
renderer takes its share too: the step rate falls 2-4x and the model that comes out is much worse.
:class:`Pace` watches the steps (wall time against the trainer's CPU time) and decides, in this order:

1. fewer torch threads (1): a thread pool on cores it does not own is slower than one thread;
2. throttle the renderer to a few fresh frames per step (the replay buffer keeps the batch varied;
   2 k fresh frames served the default model as well as 19 k, README);
3. a smaller batch (down to ``min_batch``) while the projected step count stays under ``min_steps``:
   a cosine schedule needs steps more than it needs samples per step.

It only decides; the training loop applies. No clock is read here, so tests feed it measured numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class Pace:
    """Decisions for one training run; call :meth:`observe` after every step."""

    threads: int  # torch threads now (>= 1)
    batch: int  # detector batch now
    min_batch: int
    renderer: bool  # whether there is a renderer to throttle
    min_steps: int = 400  # fewer projected steps than this: shrink the batch
    busy: float = 0.7  # CPU share of its threads below which the trainer counts as contended
    window: int = 8  # steps per decision
    skip: int = 3  # first steps not measured (allocation, first-touch)
    frames_per_step: int = 3  # renderer allowance once throttled
    throttled: bool = False
    actions: list[dict] = field(default_factory=list)
    _wall: list[float] = field(default_factory=list)
    _cpu: list[float] = field(default_factory=list)
    _seen: int = 0

    def __post_init__(self):
        if self.threads < 1 or self.batch < 1 or not 1 <= self.min_batch <= self.batch:
            raise ValueError("Pace needs threads >= 1 and 1 <= min_batch <= batch")

    def observe(self, step: int, wall_s: float, cpu_s: float, elapsed_s: float, budget_s: float) -> list[dict]:
        """One step's wall time and the trainer process's CPU time over it (all its threads).

        Returns the actions decided now (each also kept in ``actions``): dicts with ``step``, ``what``
        ('threads', 'throttle' or 'batch'), the new ``value`` and the measured ``share`` / ``step_s``.
        """
        self._seen += 1
        if self._seen <= self.skip or wall_s <= 0:
            return []
        self._wall.append(wall_s)
        self._cpu.append(max(cpu_s, 0.0))
        if len(self._wall) < self.window:
            return []
        wall, cpu = sum(self._wall), sum(self._cpu)
        step_s = sorted(self._wall)[len(self._wall) // 2]
        self._wall.clear()
        self._cpu.clear()
        share = cpu / (wall * self.threads)
        out = []
        note = {"step": step, "share": round(share, 3), "step_s": round(step_s, 3)}
        if share < self.busy:
            if self.threads > 1:
                self.threads = 1
                out.append({**note, "what": "threads", "value": 1})
            elif self.renderer and not self.throttled:
                self.throttled = True
                out.append({**note, "what": "throttle", "value": self.frames_per_step})
        if not out and budget_s != float("inf"):
            projected = step + max(budget_s - elapsed_s, 0.0) / step_s
            if projected < self.min_steps and self.batch > self.min_batch:
                # step time is roughly proportional to the batch: shrink it to reach min_steps
                want = self.batch * (projected - step) / max(self.min_steps - step, 1)
                self.batch = max(self.min_batch, min(self.batch - 1, int(want)))
                out.append({**note, "what": "batch", "value": self.batch, "projected_steps": int(projected)})
        self.actions.extend(out)
        return out
