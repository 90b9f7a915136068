"""The README's code examples run."""

from __future__ import annotations

import pathlib
import re
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _block_after(marker: str, language: str) -> str:
    text = (ROOT / "README.md").read_text()
    match = re.search(rf"<!-- {marker} -->\s*```{language}\n(.*?)```", text, re.S)
    assert match, f"no {language} block after <!-- {marker} --> in README.md"
    return match.group(1)


def test_loss_example_runs(capsys):
    exec(compile(_block_after("loss-example", "python"), "README.md", "exec"), {})
    assert "critic" in capsys.readouterr().out


def test_the_td3_drop_in_example_runs_as_a_script(tmp_path):
    script = tmp_path / "td3_drop_in.py"
    script.write_text(_block_after("td3-drop-in-example", "python"))
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=600, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.splitlines()[-1].startswith("critic loss ")


def test_robot_example_runs(capsys):
    exec(compile(_block_after("robot-example", "python"), "README.md", "exec"),
         {"__name__": "__main__"})
    assert "late steps" in capsys.readouterr().out


def test_ci_runs_the_readme_test_command():
    command = _block_after("test-command", "bash").strip()
    assert "pytest" in command
    assert "test-command" in (ROOT / ".ci" / "run").read_text()
