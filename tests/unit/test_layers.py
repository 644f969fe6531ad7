"""The house's layers import downward, and its shared vocabulary is defined once.

Layers, bottom to top: the ROS-free cores (``arcell/*`` but ``arcell/cli``) and ``sim/``; the
message conversions (``arcell_msgs_py``); the ROS nodes (``arcell_nodes``); the CLI (``arcell/cli``).
A module may import its own layer or lower ones, at the top of the file or inside a function
(a late import is still an import). ruff's TID251 bans the same imports in the cores; this test
also covers ``arcell_msgs_py`` and ``sim``, which ruff's per-file rules cannot single out.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]

CORES = sorted(p for p in (REPO / "arcell").rglob("*.py") if "cli" not in p.relative_to(REPO / "arcell").parts)
SIM = sorted((REPO / "sim").rglob("*.py"))
MSGS = sorted((REPO / "arcell_msgs_py").rglob("*.py"))
NODES = sorted((REPO / "arcell_nodes").rglob("*.py"))
CLI = sorted((REPO / "arcell" / "cli").rglob("*.py"))
BENCH = sorted((REPO / "bench").rglob("*.py"))

# layer -> module prefixes it must not import. Nothing shipped imports the tests: the installed `arcell`
# command (its benches included) runs with no repository root on sys.path, where `tests` is not found.
FORBIDDEN = {
    "cores": ("arcell.cli", "arcell_nodes", "arcell_msgs_py", "rclpy", "tests"),
    "sim": ("arcell.cli", "arcell_nodes", "arcell_msgs_py", "rclpy", "tests"),
    "msgs": ("arcell.cli", "arcell_nodes", "tests"),
    "nodes": ("arcell.cli", "tests"),
    "cli": ("tests",),
    "bench": ("tests",),
}


def imported_modules(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import in a file, function-level ones included."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
    return out


def _violations(files, banned) -> list[str]:
    bad = []
    for f in files:
        for line, mod in imported_modules(f):
            if any(mod == b or mod.startswith(b + ".") for b in banned):
                bad.append(f"{f.relative_to(REPO) if f.is_relative_to(REPO) else f.name}:{line} imports {mod}")
    return bad


@pytest.mark.parametrize("layer, files", [("cores", CORES), ("sim", SIM), ("msgs", MSGS), ("nodes", NODES),
                                          ("cli", CLI), ("bench", BENCH)])
def test_no_layer_imports_upward(layer, files):
    assert files, f"no files found for layer {layer}"
    assert _violations(files, FORBIDDEN[layer]) == []


def test_the_rule_sees_late_imports(tmp_path):
    f = tmp_path / "late.py"
    f.write_text("import numpy\n\n\ndef f():\n    from arcell_nodes.cell_link import CellLink\n    import arcell.cli.up\n")
    assert _violations([f], FORBIDDEN["cores"]) == ["late.py:5 imports arcell_nodes.cell_link",
                                                    "late.py:6 imports arcell.cli.up"]


def test_products_import_without_a_cycle():
    """The generator modules fill their own catalogues; only the registry imports them."""
    gens = [REPO / "arcell/products/builtin.py", REPO / "arcell/products/belt.py"]
    assert _violations(gens, ("arcell.products.registry", "arcell.products.format")) == []
    assert not [m for g in gens for _, m in imported_modules(g) if m == "arcell.products"]  # its __init__ loads the registry
    from arcell.products import list_products
    from arcell.products.registry import builtin_product, describe

    assert {"motor_plate_bolts", "case_study_1", "belt_drive"} <= set(list_products())
    assert describe("belt_drive").startswith("33-part")
    assert builtin_product("case_study_1").ids == ["p1", "p2", "p3", "p4", "p5"]


DEFINED_ONCE = {
    "DIRECTIONS": r"^DIRECTIONS\b.*=",
    "AXES": r"^AXES\b.*=",
    "translation": r"^def _?translation\(",
    "opposite": r"^def _?opposite\(",
    "as_pose": r"^def _?as_pose\(",
    "quat_from_matrix": r"^def quat_from_matrix\(",
    "ProductError": r"^class ProductError\b",
}


@pytest.mark.parametrize("name", list(DEFINED_ONCE))
def test_shared_names_are_defined_once(name):
    pat = re.compile(DEFINED_ONCE[name], re.M)
    where = [str(p.relative_to(REPO)) for p in CORES + SIM + MSGS + NODES if pat.search(p.read_text())]
    assert len(where) == 1, where


def test_relations_have_one_meaning_and_a_named_accessor_for_algorithm_1():
    """Fig 4.3 (c): M[+z][motor, plate] = 1 because the plate leaves the motor upwards."""
    from arcell.fixing.service import relation_arrays
    from arcell.planning.relations import extract_relations
    from arcell.products import load_product

    rel = extract_relations(load_product("motor_plate_bolts"))
    i, k = rel.index("motor"), rel.index("plate")
    leave_up = rel.free_to_leave("+z")
    assert leave_up[i, k] and not rel.free_to_leave("-z")[i, k]  # the plate cannot leave down through the motor
    assert np.shares_memory(leave_up, rel.M["+z"])  # the same array, not a second copy under another meaning
    with pytest.raises(ValueError):
        leave_up[0, 0] = True  # read-only
    arrays = relation_arrays(rel)
    for d in rel.M:
        assert np.array_equal(arrays.M[d], rel.M[d].astype(np.int8))
