"""The dashboard node's parameters (params/dashboard.yaml)."""

from __future__ import annotations

import dataclasses
import ipaddress
from dataclasses import dataclass

from arcell.params import doc


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and 'localhost'."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class DashboardParams:
    """Where the page is served and how much of the cell it shows."""

    host: str = doc("address the web server binds (a non-loopback one needs a token)", default="127.0.0.1")
    port: int = doc("TCP port of the web server (0: any free port, logged)", default=8765)
    token: str = doc("shared secret the page must present (?token=...); required off loopback", default="")
    cameras: list[str] = doc("cameras shown (names.CAMERAS)", default_factory=lambda: ["overhead", "hand_eye"])
    image_rate_hz: float = doc("JPEG frames per second and camera sent to the page (while a page is open)",
                               default=4.0)
    image_width: int = doc("width the frames are scaled down to, px", default=320)
    jpeg_quality: int = doc("JPEG quality 1-100", default=70)
    detection_max_age_s: float = doc("detections older than this (vs the frame) are not drawn", default=2.0)
    nodes: list[str] = doc("nodes whose health is shown (graph presence + their /diagnostics)",
                           default_factory=lambda: ["cell_sim", "annotator", "recorder", "detector",
                                                    "sequence_planner", "jig_planner"])
    diagnostics_stale_s: float = doc("a /diagnostics status older than this shows as stale", default=5.0)
    service_timeout_s: float = doc("longest wait for a control's service answer (replan, set product)",
                                   default=120.0)
    products: str = doc("comma-separated products offered by the product selector (empty: every built-in)",
                        default="")
    retry_bind_s: float = doc("when the port is taken: try to bind again this often", default=5.0)

    def __post_init__(self):
        if not self.host:
            raise ValueError("host must not be empty")
        if not is_loopback(self.host) and not self.token:
            raise ValueError(f"host {self.host!r} is not loopback: set a token to serve another address")
        if not 0 <= self.port <= 65535:
            raise ValueError("port must be in 0..65535")
        if not 0 < self.image_rate_hz <= 30:
            raise ValueError("image_rate_hz must be in (0, 30]")
        if not 32 <= self.image_width <= 1920:
            raise ValueError("image_width must be in [32, 1920] px")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError("jpeg_quality must be in 1..100")
        if self.diagnostics_stale_s <= 0 or self.service_timeout_s <= 0 or self.retry_bind_s <= 0:
            raise ValueError("diagnostics_stale_s, service_timeout_s and retry_bind_s must be > 0")
        if self.detection_max_age_s < 0:
            raise ValueError("detection_max_age_s must be >= 0")

    def product_list(self) -> list[str]:
        return [p.strip() for p in self.products.split(",") if p.strip()]

    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/" + (f"?token={self.token}" if self.token else "")


def served_url(params_file: str, ros_args=()) -> str:
    """The page's URL as a node started with ``params_file`` and ``-p key:=value`` ros_args will serve it."""
    from arcell.params import load

    p = load(DashboardParams, "dashboard", params_file) if params_file else DashboardParams()
    over = {}
    args = list(ros_args)
    for flag, kv in zip(args, args[1:]):
        if flag == "-p" and ":=" in kv:
            k, v = kv.split(":=", 1)
            if k in ("host", "token"):
                over[k] = v.strip("'\"")
            elif k == "port" and v.isdigit():
                over[k] = int(v)
    return dataclasses.replace(p, **over).url() if over else p.url()
