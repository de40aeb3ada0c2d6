"""Design rule 1: the pure-law packages import no I/O, clock, logging or drivers."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PURE = [
    "teleopd/control",
    "teleopd/estimation",
    "teleopd/trajectory",
    "teleopd/phase.py",
    "teleopd/safety.py",
    "teleopd/geofence.py",
    "teleopd/core.py",
]
FORBIDDEN = {"asyncio", "time", "logging", "structlog", "drivers", "socket", "threading", "os", "subprocess"}


def pure_files() -> list[Path]:
    out: list[Path] = []
    for entry in PURE:
        p = ROOT / entry
        out.extend(sorted(p.rglob("*.py")) if p.is_dir() else [p])
    return out


def imported_roots(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    roots: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            roots.add(node.module.split(".")[0])
    return roots


def test_pure_packages_exist() -> None:
    assert len(pure_files()) >= 8


@pytest.mark.parametrize("path", pure_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_pure_module_imports_no_io(path: Path) -> None:
    bad = imported_roots(path) & FORBIDDEN
    assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)} (design rule 1)"


def test_the_checker_catches_a_forbidden_import(tmp_path: Path) -> None:
    f = tmp_path / "law.py"
    f.write_text("import numpy as np\nfrom time import monotonic\n")
    assert imported_roots(f) & FORBIDDEN == {"time"}


# Design rule 14: the simulated world and the emulators model the vehicle and the devices with their own
# physics; they never import the controller's code (the shared data types, ports and errors are fine).
WORLD = ["drivers/sim", "drivers/mock", "drivers/emulators"]
CONTROLLER = (
    "teleopd.control",
    "teleopd.estimation",
    "teleopd.trajectory",
    "teleopd.model",
    "teleopd.phase",
    "teleopd.safety",
    "teleopd.geofence",
    "teleopd.core",
    "teleopd.wiring",
)


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def controller_imports(path: Path) -> set[str]:
    return {m for m in imported_modules(path) if any(m == c or m.startswith(c + ".") for c in CONTROLLER)}


@pytest.mark.parametrize(
    "path",
    [p for d in WORLD for p in sorted((ROOT / d).rglob("*.py"))],
    ids=lambda p: str(p.relative_to(ROOT)),
)
def test_the_simulated_world_and_emulators_import_no_controller_code(path: Path) -> None:
    bad = controller_imports(path)
    assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)} (design rule 14)"


def test_the_world_checker_catches_a_controller_import(tmp_path: Path) -> None:
    f = tmp_path / "plant.py"
    f.write_text("from teleopd.messages import AttitudeReading\nfrom teleopd.control.thrust_model import x\n")
    assert controller_imports(f) == {"teleopd.control.thrust_model"}
