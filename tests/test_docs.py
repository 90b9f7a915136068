"""The docs: every Python block runs as a script of its own, the site builds with warnings
as errors, the config reference is the schema's, the README stays a front page, and no
page points at a file the repository does not have."""

from __future__ import annotations

import os
import pathlib
import re
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAGES = sorted((ROOT / "docs").glob("*.md"))
DOCUMENTS = [ROOT / "README.md", *PAGES, ROOT / "benchmarks" / "README.md"]


def _blocks(language: str) -> list[tuple[str, int, str]]:
    """(file, line, code) of every fenced ``language`` block in the docs and the README."""
    found = []
    for document in DOCUMENTS:
        text = document.read_text()
        for match in re.finditer(rf"^```{language}\n(.*?)^```", text, re.S | re.M):
            line = text[:match.start()].count("\n") + 1
            found.append((str(document.relative_to(ROOT)), line, match.group(1)))
    return found


def _marked(marker: str, language: str = "bash") -> str:
    text = (ROOT / "README.md").read_text()
    match = re.search(rf"<!-- {marker} -->\s*```{language}\n(.*?)```", text, re.S)
    assert match, f"no {language} block after <!-- {marker} --> in README.md"
    return match.group(1).strip()


def _run(args: list[str], cwd: pathlib.Path, timeout: int) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, cwd=cwd,
                          env=env)


@pytest.mark.parametrize("where,line,code", _blocks("python"),
                         ids=[f"{where}:{line}" for where, line, _ in _blocks("python")])
def test_every_python_block_runs_as_a_script(where, line, code, tmp_path):
    script = tmp_path / "block.py"
    script.write_text(code)
    done = _run([sys.executable, str(script)], tmp_path, timeout=600)
    assert done.returncode == 0, f"{where}, line {line}:\n{done.stderr[-3000:]}"


def test_the_python_blocks_are_found():
    where = {where for where, _, _ in _blocks("python")}
    assert {"docs/loss.md", "docs/robot.md", "docs/tasks.md", "docs/concepts.md"} <= where


def test_the_site_builds_with_warnings_as_errors(tmp_path):
    done = _run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir",
                 str(tmp_path / "site")], ROOT, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (tmp_path / "site" / "loss" / "index.html").is_file()


def test_the_config_reference_is_the_schemas_own():
    from reshil.config import reference_markdown

    assert (ROOT / "docs" / "config.md").read_text() == reference_markdown(), \
        "docs/config.md is out of date: python -m reshil.config > docs/config.md"


def test_the_readme_is_a_front_page():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 200
    assert "pytest" in _marked("test-command")
    assert "reshil train" in _marked("main-command")
    assert "test-command" in (ROOT / ".ci" / "run").read_text()


def test_the_install_commands_pin_every_recorded_numerical_library():
    """The README's two commands install with constraints.txt, and it pins one version of
    each library a run records in config.json (``reshil.NUMERIC_LIBRARIES``)."""
    import re

    import reshil

    pinned = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, version = line.split("==")
            pinned[re.sub("[-_]", "_", name.strip())] = version.strip()
    assert set(reshil.NUMERIC_LIBRARIES) <= set(pinned), \
        set(reshil.NUMERIC_LIBRARIES) - set(pinned)
    for marker in ("test-command", "main-command"):
        assert "-c constraints.txt" in _marked(marker), marker


def test_the_smoke_command_trains_end_to_end(tmp_path):
    command = _marked("smoke-command")
    assert command.startswith("reshil train ")
    done = _run([sys.executable, "-m", "reshil.cli", *command.split()[1:], "--quiet"],
                tmp_path, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "| res_hil" in done.stdout and (tmp_path / "runs" / "smoke" / "metrics.csv").is_file()


# A path in backticks or a link that names a file of the project.
_PATH = re.compile(r"(?:`|\]\()((?:\.\./)?(?:reshil|envs|recipes|benchmarks|tests|docs|\.ci)"
                   r"/[\w./-]+?)(?:[`)#:]| )")


def test_no_document_or_comment_points_outside_the_repository():
    outside = re.compile(r"SPEC\.md|NOTES\.md|STYLE\.md|\.\./shared|\bshared/seeds|\bSPEC\b")
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.split()
    hits = []
    for name in tracked:
        path = ROOT / name
        if path.suffix not in {".py", ".md", ".toml", ".yml", ".cfg", ".txt", ""} or \
                name == "tests/test_docs.py" or not path.is_file():
            continue
        for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if outside.search(line):
                hits.append(f"{name}:{number}: {line.strip()[:100]}")
    assert not hits, "\n".join(hits)


def test_every_file_the_docs_name_exists():
    missing = []
    for document in DOCUMENTS:
        for match in _PATH.finditer(document.read_text()):
            name = match.group(1).rstrip(".")
            base = document.parent if name.startswith("../") else ROOT
            if not (base / name).exists():
                missing.append(f"{document.relative_to(ROOT)}: {name}")
    assert not missing, "\n".join(missing)


def _commands() -> list[tuple[str, str]]:
    """(file, command) of every line of the docs' bash blocks (continuations joined,
    comments and optional ``[...]`` parts dropped)."""
    found = []
    for where, _, code in _blocks("bash"):
        for line in code.replace("\\\n", " ").splitlines():
            line = re.sub(r"\s+#.*$", "", line)
            line = re.sub(r"\[[^\]]*\]", "", line).strip()
            if line:
                found.append((where, line))
    return found


# Commands that name what only the reader has: their own module, a finished run's folder.
_READERS_OWN = ("my_pkg.", "--resume")


def test_every_reshil_command_in_the_docs_is_valid(capsys):
    """``reshil train`` lines resolve their recipe and config (``--print-config``, nothing
    built); every other ``reshil`` line parses."""
    from reshil import cli

    checked = 0
    for where, line in _commands():
        if not line.startswith("reshil "):
            continue
        argv = line.split()[1:]
        if argv[0] == "train" and not any(mark in line for mark in _READERS_OWN) \
                and "--help" not in argv:
            code = cli.main([*argv, "--print-config"])
            assert code == 0, f"{where}: {line}\n{capsys.readouterr().err}"
        else:
            try:
                args, extras = cli.build_parser().parse_known_args(argv)
            except SystemExit as stop:
                assert stop.code == 0, f"{where}: {line}\n{capsys.readouterr().err}"
                continue
            assert all("=" in item for item in extras), f"{where}: {line}: {extras}"
        checked += 1
    capsys.readouterr()
    assert checked >= 20


def test_every_script_command_in_the_docs_is_valid(tmp_path):
    """``python benchmarks/X.py ...`` and ``python -m ...`` lines: the script exists, its
    parser takes the values it reads before ``--help``, and every option is in its help."""
    checked = 0
    for where, line in _commands():
        if not line.startswith("python ") or line.startswith("python3 -m venv"):
            continue
        argv = line.split()[1:]
        if argv[0] == "-m" and argv[1].startswith("reshil_recipes."):
            argv = [*argv, "--print-config"]
        else:
            assert (ROOT / argv[0]).is_file(), f"{where}: {line}: no {argv[0]}"
            # --help goes before a "--" separator: after it, it would be a passed-on
            # override and the script would run its job instead of printing its help
            cut = argv.index("--") if "--" in argv else len(argv)
            argv = [str(ROOT / argv[0]), *argv[1:cut], "--help"]
        done = _run([sys.executable, *argv], tmp_path, timeout=120)
        assert done.returncode == 0, f"{where}: {line}\n{done.stderr[-1500:]}"
        if argv[-1] == "--help":  # argparse stops at --help: the options must be in it
            for option in {item.split("=")[0] for item in argv[1:-1] if item.startswith("--")}:
                assert re.search(rf"{re.escape(option)}\b", done.stdout), \
                    f"{where}: {line}: {option} is not an option of {argv[0]}"
        checked += 1
    assert checked >= 15
