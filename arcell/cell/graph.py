"""What the whole-cell scenario needs of the running node graph, as a ROS-free protocol.

:func:`arcell.cell.scenario.run` takes a :class:`GraphLink` and an executor
:class:`~arcell.cell.executor.CellPort` from its caller: ``arcell up`` builds them over ROS
(``arcell_nodes.cell_link.CellLink`` and ``RosPort``); a test can build them in-process over a
``sim.Cell`` (``arcell.cell.executor.DirectPort``). The core never imports the ROS layer.
"""

from __future__ import annotations

from typing import Protocol


class LinkError(RuntimeError):
    """A node did not answer, or answered success=False (the message says which and why)."""


class GraphLink(Protocol):
    """The graph as the scenario sees it: latched plans, services, parameters, the cell's commands.

    assembly_plans / fixing_plans : every arcell.assembly_plan/1 / arcell.fixing_plan/1 payload
        received so far, oldest first (appended to while the scenario runs).
    """

    assembly_plans: list[dict]
    fixing_plans: list[dict]

    def trigger(self, service: str, timeout: float | None = None) -> tuple[bool, str]:
        """Call a std_srvs/Trigger service: (success, message). LinkError when nobody answers."""

    def set_params(self, node: str, timeout: float | None = None, **values) -> list[str]:
        """Set parameters of ``node``; the reasons of the ones it rejected (empty: all set)."""

    def cmd(self, op: str, **kw) -> dict:
        """One ``arcell.cell_command/1`` request to the cell (sim.commands); LinkError with its reason."""

    def watch_image(self, camera: str) -> None:
        """Start keeping the latest frame of ``camera``."""

    def image_after(self, camera: str, t_sim: float, timeout: float = 30.0):
        """The first frame of a watched camera stamped at or after sim time ``t_sim`` ((h, w, 3) uint8)."""

    def watch_detections(self) -> None:
        """Start keeping the detector node's detections (/perception/detections)."""

    def detections_after(self, t_sim: float, timeout: float = 30.0) -> dict | None:
        """The detector node's arcell.detections/1 payload of the first frame stamped at or after sim time
        ``t_sim`` (None: none came within ``timeout`` wall seconds, e.g. the node is down)."""

    def wait_sim(self, seconds: float) -> None:
        """Return once the cell's simulation time has advanced ``seconds``."""

    def sim_time(self, timeout: float = 30.0) -> float:
        """The cell's current simulation time, s."""

    def publish_steps(self, payload: dict) -> None:
        """Publish the run's step states (arcell.cell.steps.steps_payload), latched, for live views."""

    def publish_collection_frame(self, frame) -> None:
        """Publish one frame of the run's own collection session (arcell.perception.collection.CollectedFrame:
        image, camera info, the marker annotator's labels) for the run's bag."""

    def publish_collection_progress(self, values: dict[str, str], message: str) -> None:
        """Publish a collection session's live coverage (arcell.perception.progress keys) on /recording/progress."""

    def close(self) -> None:
        """Release the link (the scenario calls it once, at the end of its run)."""
