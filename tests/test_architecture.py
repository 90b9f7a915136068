"""Which way imports run, and how the project installs."""

from __future__ import annotations

import ast
import pathlib
import shutil
import subprocess
import sys
import zipfile

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _imports(path: pathlib.Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


# The method's parts: they work on any TorchRL env, so they never import the adapter to
# reshil's tasks (reshil.tasks), the tasks themselves, or reshil.config (whose TrainConfig
# holds the simulated operator's settings); their settings are reshil.settings' sections.
METHOD_PARTS = ("keys", "storing", "shaping", "nstep", "buffers", "loss", "networks",
                "transforms", "files", "recipes", "settings", "learners")


def _modules_imported(path: pathlib.Path) -> set[str]:
    """Full dotted names a file imports (``from reshil import tasks`` is ``reshil.tasks``),
    function-local imports included."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def import_violations(root: pathlib.Path) -> list[str]:
    """Imports that run the wrong way in the tree at ``root``: the library importing its
    recipes, the method's parts importing the task adapter or the tasks."""
    found = []
    for path in sorted((root / "reshil").rglob("*.py")):
        imported = _modules_imported(path)
        name = path.relative_to(root)
        if any(module.split(".")[0] == "reshil_recipes" for module in imported):
            found.append(f"{name} imports reshil_recipes (the library never imports its "
                         "recipes: they are found through reshil.recipes)")
        if path.stem == "tasks" and any(module.startswith(("reshil.base_policy",
                                                           "reshil.networks",
                                                           "reshil.task_tools"))
                                        for module in imported):
            found.append(f"{name} (the adapter) imports a policy or the task tools")
        if path.stem in METHOD_PARTS and \
                any(module in ("reshil.tasks", "reshil_envs", "reshil.config") or
                    module.startswith(("reshil.tasks.", "reshil_envs.", "reshil.config."))
                    for module in imported):
            found.append(f"{name} imports the task adapter, the tasks or reshil.config")
    return found


def test_imports_run_one_way():
    assert import_violations(ROOT) == []


@pytest.mark.parametrize("planted", [
    ("reshil/cli.py", "import reshil_recipes.res_hil\n"),
    ("reshil/train.py", "    from reshil_recipes import common\n"),
    ("reshil/loss.py", "from reshil import tasks\n"),
    ("reshil/buffers.py", "import reshil_envs\n"),
    ("reshil/tasks.py", "from reshil import networks\n"),
    ("reshil/shaping.py", "from reshil.config import TrainConfig\n"),
])
def test_the_import_check_fails_on_an_import_the_wrong_way(tmp_path, planted):
    file, line = planted
    shutil.copytree(ROOT / "reshil", tmp_path / "reshil")
    target = tmp_path / file
    text = target.read_text()
    if line.startswith(" "):  # inside a function: after the first def's first line
        start = text.index("\ndef ")
        end = text.index("\n", start + 1) + 1
        text = text[:end] + line + text[end:]
    else:
        text = line + text
    target.write_text(text)
    assert len(import_violations(tmp_path)) == 1


def test_envs_imports_only_the_simulator_stack():
    allowed = {"__future__", "abc", "collections", "dataclasses", "enum", "os", "typing",
               "mujoco", "dm_control", "dm_env", "numpy"}
    for path in sorted((ROOT / "envs").glob("*.py")):
        assert _imports(path) <= allowed, f"{path.name} imports {_imports(path) - allowed}"


def test_only_the_adapter_its_tools_and_the_config_import_the_tasks():
    # config.py: TrainConfig's sim_operator section is the simulated operator's settings
    for path in sorted((ROOT / "reshil").rglob("*.py")):
        if path.name in ("tasks.py", "task_tools.py", "config.py"):
            continue
        assert "reshil_envs" not in _imports(path), f"{path} imports reshil_envs"


def test_installed_package_maps_envs_to_reshil_envs(tmp_path):
    """Run from elsewhere, so the checkout is not on sys.path: ``reshil_envs`` resolves to
    this checkout's envs/ (the editable install), and no top-level ``envs`` exists."""
    probe = ("import importlib.util, reshil_envs; print(reshil_envs.__file__); "
             "print(importlib.util.find_spec('envs'))")
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, check=True,
                         capture_output=True, text=True).stdout.splitlines()
    assert pathlib.Path(out[0]).parent == ROOT / "envs"
    assert out[1] == "None"


def test_wheel_installs_envs_as_reshil_envs(tmp_path):
    """A regular (non-editable) install: the wheel holds reshil_envs/, never envs/."""
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "-q", "-w", str(tmp_path), str(ROOT)], check=True)
    wheel = next(tmp_path.glob("reshil-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    assert "reshil_envs/__init__.py" in names and "reshil_envs/peg_in_hole.py" in names
    assert not any(name.startswith("envs/") for name in names)
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q",
                    "--target", str(target), str(wheel)], check=True)
    probe = ("import reshil_envs, reshil; "
             "print(reshil_envs.__file__); print(reshil_envs.task_names())")
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, check=True,
                         capture_output=True, text=True,
                         env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"}).stdout
    assert str(target) in out and "peg_in_hole_easy" in out
