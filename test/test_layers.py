"""The house's layer contract (docs/architecture.md): imports point inward only, and the pure
layers (core, sims, experiments) never load ROS. Checked statically with import-linter (every
import statement, function-level ones included) and at run time in a fresh interpreter."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
LINT = str(Path(sys.executable).parent / "lint-imports")
ROS_MODULES = ("rclpy", "std_msgs", "geometry_msgs", "rcl_interfaces")


def lint(cwd: Path, extra_path: Path | None = None) -> subprocess.CompletedProcess[str]:
    """`lint-imports` with the contracts of `cwd`/pyproject.toml, the packages found first in
    `extra_path` (a copy of the tree) when given."""
    env = None
    if extra_path is not None:
        import os

        env = dict(os.environ, PYTHONPATH=str(extra_path))
    return subprocess.run([LINT, "--no-cache", "--no-logo"], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=120)


def test_the_tree_keeps_every_contract():
    run = lint(REPO_ROOT)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "broken" in run.stdout and "0 broken" in run.stdout, run.stdout


@pytest.fixture
def tree_copy(tmp_path: Path) -> Path:
    """The two packages and the contracts, copied, to plant wrong imports in."""
    for package in ("marl_ros", "sim_nodes"):
        shutil.copytree(REPO_ROOT / package, tmp_path / package,
                        ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO_ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    return tmp_path


def plant(path: Path, line: str) -> None:
    """Append a function whose body holds `line` (a lazy import is still an import)."""
    path.write_text(path.read_text() + f"\n\ndef _planted():\n    {line}\n")


@pytest.mark.parametrize(("module", "line", "contract"), [
    ("marl_ros/core/omega.py", "import rclpy", "never import ROS"),
    ("marl_ros/sims/pst.py", "from std_msgs.msg import String", "never import ROS"),
    ("marl_ros/experiments/stats.py", "from rclpy.node import Node", "never import ROS"),
    ("marl_ros/sims/gridworld.py", "from marl_ros.experiments import stats", "layers"),
    ("marl_ros/core/features.py", "import marl_ros.sims", "layers"),
    ("marl_ros/experiments/plots.py", "from marl_ros.ros import procs", "layers"),
    ("marl_ros/ros/procs.py", "from marl_ros.recording import pattern", "layers"),
    ("marl_ros/core/agent.py", "import sim_nodes", "facade"),
])
def test_a_planted_wrong_import_breaks_the_contract(tree_copy, module, line, contract):
    plant(tree_copy / module, line)
    run = lint(tree_copy, extra_path=tree_copy)
    assert run.returncode != 0, run.stdout
    broken = [ln for ln in run.stdout.splitlines() if ln.rstrip().endswith("BROKEN")]
    assert any(contract in ln for ln in broken), run.stdout
    importer = module[:-3].replace("/", ".")
    assert importer in run.stdout, run.stdout


def test_pure_layers_load_no_ros_at_run_time():
    """Every module of core, sims and experiments imported in a fresh interpreter: none of
    them pulls rclpy or a message package in."""
    code = (
        "import importlib, json, pkgutil, sys\n"
        "import marl_ros.core, marl_ros.sims, marl_ros.experiments\n"
        "names = []\n"
        "for pkg in (marl_ros.core, marl_ros.sims, marl_ros.experiments):\n"
        "    for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
        "        importlib.import_module(info.name)\n"
        "        names.append(info.name)\n"
        f"print(json.dumps([names, sorted(m for m in sys.modules if m.split('.')[0] in "
        f"{ROS_MODULES!r})]))\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=REPO_ROOT)
    assert run.returncode == 0, run.stderr
    names, ros_loaded = json.loads(run.stdout.strip().splitlines()[-1])
    assert "marl_ros.core.omega" in names and "marl_ros.sims.pst" in names
    assert ros_loaded == [], f"pure modules loaded {ros_loaded}"


def public_definitions_without_docstring() -> list[str]:
    """Every public function, class and method of marl_ros and sim_nodes that has no
    docstring (property setters excepted: the getter documents the property)."""
    import ast

    missing = []
    for path in sorted([*REPO_ROOT.glob("marl_ros/**/*.py"), *REPO_ROOT.glob("sim_nodes/*.py")]):
        def visit(node: ast.AST, prefix: str, path: Path = path) -> None:
            for child in ast.iter_child_nodes(node):
                if not isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                    continue
                if child.name.startswith("_"):
                    continue
                setter = any(isinstance(d, ast.Attribute) and d.attr == "setter"
                             for d in getattr(child, "decorator_list", []))
                if ast.get_docstring(child) is None and not setter:
                    missing.append(f"{path.relative_to(REPO_ROOT)}:{child.lineno} "
                                   f"{prefix}{child.name}")
                if isinstance(child, ast.ClassDef):
                    visit(child, f"{prefix}{child.name}.")
        visit(ast.parse(path.read_text()), "")
    return missing


def test_every_public_definition_has_a_docstring():
    assert public_definitions_without_docstring() == []


def test_sim_nodes_is_the_facade_of_marl_ros_sims():
    import marl_ros.sims
    import sim_nodes

    assert sim_nodes.make_domain is marl_ros.sims.make_domain
    assert set(sim_nodes.__all__) <= set(dir(marl_ros.sims))
    run = subprocess.run([sys.executable, "-m", "sim_nodes.node"], capture_output=True,
                         text=True, timeout=60, cwd=REPO_ROOT)
    assert run.returncode == 2 and "usage:" in run.stderr, run.stderr
