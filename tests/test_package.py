"""The package contract: import cost, CLI entry points, README/CI sync, lint."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def quick_start_lines() -> list[str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## Quick start", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S)
    assert block, "README Quick start has no ```bash block"
    return block.group(1).strip().splitlines()


def test_quick_start_has_install_and_test_lines():
    lines = quick_start_lines()
    assert len(lines) == 2, lines
    assert lines[0].startswith("pip install ") and "odinseg" in lines[0]
    assert lines[1].startswith("pip install ") and "pytest" in lines[1]


def test_ci_runs_both_readme_lines_in_a_fresh_venv():
    script = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    # .ci/run extracts the lines itself; check its extraction gives the README's two lines.
    extraction = script.split("<<'PY'\n", 1)[1].split("\nPY\n", 1)[0]
    out = subprocess.run([sys.executable, "-c", extraction], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout.strip().splitlines()
    assert out == quick_start_lines()
    # both run verbatim, in a venv made in a temporary folder whose bin comes first on PATH
    assert 'bash -euo pipefail -c "$install_line"' in script
    assert 'bash -euo pipefail -c "$test_line"' in script
    assert script.index("$install_line\"") < script.index("$test_line\"")
    assert 'python3 -m venv "$venv"' in script and "mktemp -d" in script
    assert 'PATH="$venv/bin:$PATH"' in script
    assert script.splitlines()[1:20] and "set -euo pipefail" in script


def test_import_is_cheap():
    code = ("import sys, time; t = time.perf_counter(); import odinseg; "
            "dt = time.perf_counter() - t; "
            "heavy = [m for m in ('torch', 'scipy', 'cv2', 'numpy') if m in sys.modules]; "
            "print(dt, heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split(maxsplit=1)
    assert float(out[0]) < 1.0
    assert out[1].strip() == "[]", f"heavy modules imported by `import odinseg`: {out[1]}"


@pytest.mark.parametrize("entry", [[sys.executable, "-m", "odinseg"], ["odinseg"]])
def test_cli_help(entry):
    if entry == ["odinseg"] and shutil.which("odinseg") is None:
        pytest.skip("console script not installed")
    result = subprocess.run([*entry, "--help"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "usage: odinseg" in result.stdout


def test_every_subcommand_has_help():
    from odinseg.cli import COMMANDS

    for name in COMMANDS:
        result = subprocess.run([sys.executable, "-m", "odinseg", name, "--help"],
                                capture_output=True, text=True)
        assert result.returncode == 0, (name, result.stderr)
        assert f"usage: odinseg {name}" in result.stdout


def test_ruff_clean():
    ruff = shutil.which("ruff")
    if ruff is None:
        pytest.skip("ruff not installed (it is in the test extras)")
    result = subprocess.run([ruff, "check", "odinseg", "tests", "benchmarks"], cwd=ROOT,
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def test_installed_dependencies_are_the_declared_ones():
    # what the suite runs against must be what pyproject.toml admits (a new major release of a
    # dependency is either tested here or excluded by its requirement)
    from importlib.metadata import PackageNotFoundError, requires, version

    from packaging.requirements import Requirement

    checked = 0
    for line in requires("odinseg"):
        requirement = Requirement(line)
        if requirement.marker is not None:  # extras
            continue
        try:
            installed = version(requirement.name)
        except PackageNotFoundError:
            raise AssertionError(f"{requirement.name} is a dependency but not installed") from None
        assert requirement.specifier.contains(installed, prereleases=True), (requirement, installed)
        assert "<" in str(requirement.specifier), f"{requirement}: no upper bound on the major version"
        checked += 1
    assert checked >= 9


def test_model_never_imports_the_user_face():
    """Layering: odinseg.model builds on geometry/data/checkpoint, never on odinseg.inference."""
    offenders = [str(path.relative_to(ROOT)) for path in (ROOT / "odinseg" / "model").rglob("*.py")
                 if "odinseg.inference" in path.read_text(encoding="utf-8")]
    assert offenders == []
