"""replay/ is laid out by when its code runs (README "What is here", docs of the three
subpackages): imports point from offline to the log to the vehicle part, everything may
import replay/format.py, which imports no other part of replay; and no module of replay
imports itself back through others (no circle), counting imports inside functions too."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
#: which part may import which (besides itself and replay.format)
RANK = {"vehicle": 0, "log": 1, "offline": 2}


def module_name(path: Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")


def imported_modules(path: Path) -> set[str]:
    """Every replay module ``path`` imports, at module level or inside a function."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "replay" or node.module in {f"replay.{part}" for part in RANK}:
                found.update(f"{node.module}.{alias.name}" for alias in node.names)
            elif node.module.startswith("replay."):
                found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names if alias.name.startswith("replay."))
    return found


GRAPH = {module_name(p): imported_modules(p) for p in sorted((ROOT / "replay").rglob("*.py"))}


def part(module: str) -> str:
    return module.split(".")[1] if module.count(".") else ""


def test_the_three_parts_hold_every_module_but_the_format():
    loose = [m for m in GRAPH if part(m) not in RANK and m not in ("replay", "replay.format")]
    assert loose == [], f"modules outside vehicle/, log/, offline/: {loose}"


@pytest.mark.parametrize("module", sorted(GRAPH))
def test_imports_point_from_offline_to_the_log_to_the_vehicle(module):
    if module == "replay.format":
        assert {m for m in GRAPH[module] if m.startswith("replay")} == set()
        return
    if part(module) not in RANK:
        return
    upward = sorted(m for m in GRAPH[module] if part(m) in RANK and RANK[part(m)] > RANK[part(module)])
    assert upward == [], f"{module} imports {upward}, a part that runs later"


def test_no_import_circle():
    done = set()  # modules whose imports lead to no circle

    def visit(module, path):
        for target in sorted(GRAPH.get(module, ())):
            if target in path:
                raise AssertionError("import circle: " + " -> ".join(path[path.index(target):] + [target]))
            if target not in done:
                visit(target, path + [target])
        done.add(module)

    for module in GRAPH:
        visit(module, [module])


def test_the_checker_sees_an_upward_import_inside_a_function(tmp_path):
    """The rules above can fail: a vehicle module importing offline code is caught."""
    source = tmp_path / "mod.py"
    source.write_text("def f():\n    from replay.offline.engine import load_ride\n")
    assert imported_modules(source) == {"replay.offline.engine"}
    assert RANK[part("replay.offline.engine")] > RANK[part("replay.vehicle.pipeline")]


def test_a_ride_and_a_plain_replay_do_not_import_scipy_signal():
    """scipy.signal takes most of a second to import; only an excited ride (the excitation's
    filter) and identification need it, so riding and replaying a plain log start without it."""
    import subprocess
    import sys

    probe = ("import sys, replay.vehicle.excitation, replay.offline.engine, tools.ride_cmd, tools.replay_cmd; "
             "print('scipy.signal' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False"
