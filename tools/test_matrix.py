#!/usr/bin/env python3
"""Run the pytest suite once per bpy version and print one summary line each.

Usage: test_matrix.py NAME:ENV:INSTALL_ENV [...] [-- PYTEST_ARGS]

ENV is a virtual environment with bpy, numpy, embreex, xatlas and pytest;
INSTALL_ENV one with bpy and pytest only (same bpy, Python and numpy), handed
to the install-from-zip test as PHOTON_BAKE_INSTALL_TEST_PYTHON. pytest runs
with DeprecationWarnings as errors. A missing environment or interpreter is an
error, never a skip. Exits non-zero if any run fails (including "no tests").
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SUMMARY = re.compile(r"\d+ (passed|failed|errors?|skipped|deselected|xfailed|xpassed)|no tests ran")
# Deprecated API (Blender's RNA deprecations, numpy's) fails the matrix: it is where the next version breaks.
STRICT = ["-W", "error::DeprecationWarning"]
DESCRIBE = (
    "import sys, importlib.metadata as m; "
    "print(m.version('bpy'), '%d.%d' % sys.version_info[:2], m.version('numpy'))"
)


def python_of(env: str) -> Path:
    python = REPO / env / "bin" / "python"
    if not python.is_file():
        raise SystemExit(f"error: {python} is missing: create it with `make {env}/.stamp` (or `make venvs-matrix`)")
    return python


def describe(python: Path) -> tuple[str, str, str]:
    """(bpy version, Python major.minor, numpy version) of an environment."""
    result = subprocess.run([str(python), "-c", DESCRIBE], capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"error: {python} cannot report its bpy version:\n{result.stderr}")
    bpy_version, python_version, numpy_version = result.stdout.split()
    return bpy_version, python_version, numpy_version


def run_suite(python: Path, install_python: Path, pytest_args: list[str]) -> tuple[int, str]:
    """Run pytest, echoing its output; return (exit code, pytest's final summary)."""
    env = dict(os.environ, PHOTON_BAKE_INSTALL_TEST_PYTHON=str(install_python))
    command = [str(python), "-m", "pytest", "-q", *STRICT, "tests", *pytest_args]
    proc = subprocess.Popen(command, cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
    summary = ""
    for line in proc.stdout:
        sys.stdout.write(line)
        if SUMMARY.search(line):
            summary = line.strip().strip("=").strip()
    rc = proc.wait()
    return rc, summary or f"pytest exited with code {rc}"


def main(argv: list[str]) -> int:
    if "--" in argv:
        split = argv.index("--")
        entries, pytest_args = argv[:split], argv[split + 1:]
    else:
        entries, pytest_args = argv, []
    if not entries:
        raise SystemExit(__doc__)

    matrix = []
    for entry in entries:
        try:
            name, env, install_env = entry.split(":")
        except ValueError:
            raise SystemExit(f"error: expected NAME:ENV:INSTALL_ENV, got {entry!r}") from None
        python, install_python = python_of(env), python_of(install_env)
        versions, install_versions = describe(python), describe(install_python)
        if versions != install_versions:
            raise SystemExit(f"error: {install_env} (bpy {install_versions[0]}, Python {install_versions[1]}, numpy "
                             f"{install_versions[2]}) does not match {env} (bpy {versions[0]}, Python {versions[1]}, "
                             f"numpy {versions[2]}): the install-from-zip test would test another Blender")
        label = f"bpy {versions[0]} (Python {versions[1]}, numpy {versions[2]})"
        matrix.append((name, python, install_python, label))

    results = []
    for name, python, install_python, label in matrix:
        print(f"\n===== {name}: {label} [{python.parent.parent.name}] =====", flush=True)
        rc, summary = run_suite(python, install_python, pytest_args)
        results.append((rc, f"{label}: {summary}"))

    print("\n===== test matrix =====")
    for rc, line in results:
        print(line if rc == 0 else f"{line}  <-- FAILED (exit code {rc})")
    return 0 if all(rc == 0 for rc, _ in results) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
