"""arcell.params.from_ros_args: a node's params read from its command line, without ROS."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from arcell.params import doc, from_ros_args


@dataclass(frozen=True)
class P:
    rate: float = doc("a rate", default=1.0)
    name: str = doc("a name", default="a")
    flags: list[str] = doc("some flags", default_factory=list)


def test_from_ros_args_reads_params_files_overrides_and_the_node_name_as_ros_would(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("/**:\n  ros__parameters: {rate: 2}\nother:\n  ros__parameters: {name: b, unknown: 1}\n"
                 "mine:\n  ros__parameters: {name: c}\n")
    argv = ["arcell_nodes.x", "--ros-args", "--params-file", str(f), "-p", "flags:=[u, v]", "-r", "__node:=other"]
    assert from_ros_args(P, "mine", argv) == P(rate=2.0, name="b", flags=["u", "v"])  # unknown skipped
    assert from_ros_args(P, "mine", argv[:6]) == P(rate=2.0, name="c", flags=["u", "v"])
    assert from_ros_args(P, "mine", ["x", "-p", "rate:=5"]) == P()  # not after --ros-args: not ROS's
    with pytest.raises(ValueError, match="rate"):
        from_ros_args(P, "mine", ["x", "--ros-args", "-p", "rate:=fast"])
