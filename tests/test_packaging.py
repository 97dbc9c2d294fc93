"""Checks on the extension zips that `make extension` writes into dist/.

Nothing is built here: `make test` builds the zips first. Run
`make extension` before running this file on its own.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DIST = REPO / "dist"
PACKAGE_DIR = REPO / "photon_bake"


def _load_tool(name: str):
    spec = importlib.util.spec_from_file_location(f"photon_bake_tools_{name}", REPO / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


build_extension = _load_tool("build_extension")
fetch_wheels = _load_tool("fetch_wheels")

MANIFEST = tomllib.loads((REPO / "blender_manifest.toml").read_text(encoding="utf-8"))
PLATFORMS = MANIFEST["platforms"]
BUNDLED = sorted(fetch_wheels.PACKAGES)


def zip_path(platform: str) -> Path:
    return DIST / f"{MANIFEST['id']}-{MANIFEST['version']}-{platform.replace('-', '_')}.zip"


def zip_names(platform: str) -> list[str]:
    path = zip_path(platform)
    if not path.is_file():
        pytest.fail(f"{path.relative_to(REPO)} is missing: run `make extension`")
    with zipfile.ZipFile(path) as zf:
        return zf.namelist()


def zip_manifest(platform: str) -> dict:
    with zipfile.ZipFile(zip_path(platform)) as zf:
        return tomllib.loads(zf.read("blender_manifest.toml").decode("utf-8"))


def source_files() -> list[str]:
    return sorted(
        p.relative_to(PACKAGE_DIR).as_posix()
        for p in PACKAGE_DIR.rglob("*")
        if p.is_file() and "__pycache__" not in p.parts and p.suffix not in (".pyc", ".pyo")
        and not any(part.startswith(".") for part in p.relative_to(PACKAGE_DIR).parts)
    )


def test_manifest_lists_every_bundled_wheel():
    listed = {Path(w).name for w in MANIFEST["wheels"]}
    for package in BUNDLED:
        for python in fetch_wheels.PYTHONS:
            for platform in PLATFORMS:
                assert any(fetch_wheels.wheel_matches(w, package, python, platform) for w in listed), (
                    f"no {package} wheel for Python {python} on {platform} in blender_manifest.toml "
                    "(run `make wheels`)")


@pytest.mark.parametrize("platform", PLATFORMS)
def test_zip_exists_per_platform(platform):
    assert zip_path(platform).is_file(), f"{zip_path(platform)} missing: run `make extension`"


def test_linux_zip_has_manifest_and_init_at_root():
    names = zip_names("linux-x64")
    assert "blender_manifest.toml" in names
    assert "__init__.py" in names
    assert not any(n.startswith("photon_bake/") for n in names), "package must sit at the zip root"


def test_linux_zip_has_package_modules():
    names = set(zip_names("linux-x64"))
    # Subpackages are checked once they exist in the source tree (engine/ and blender/ are written separately).
    for subpackage in [s for s in ("engine", "blender") if (PACKAGE_DIR / s).is_dir()]:
        assert any(n.startswith(f"{subpackage}/") and n.endswith(".py") for n in names), (
            f"no {subpackage}/ modules in the zip")
    missing = [f for f in source_files() if f not in names]
    assert not missing, f"source files missing from the zip (stale build?): {missing}"


def test_linux_zip_has_no_build_junk():
    junk = [n for n in zip_names("linux-x64")
            if "__pycache__/" in n or n.endswith((".pyc", ".pyo")) or n.startswith(("tests/", ".")) or "/." in n]
    assert not junk


@pytest.mark.parametrize("platform", PLATFORMS)
def test_zip_bundles_cp311_and_cp313_wheels(platform):
    wheels = sorted(Path(n).name for n in zip_names(platform) if n.startswith("wheels/") and n.endswith(".whl"))
    for package in BUNDLED:
        for python in fetch_wheels.PYTHONS:
            found = [w for w in wheels if fetch_wheels.wheel_matches(w, package, python, platform)]
            assert len(found) == 1, f"{package} for Python {python} on {platform}: {found} in {wheels}"
    unexpected = [w for w in wheels if not any(fetch_wheels.wheel_matches(w, package, python, platform)
                                               for package in BUNDLED for python in fetch_wheels.PYTHONS)]
    assert unexpected == [], f"unexpected wheels: {unexpected}"
    generated = zip_manifest(platform)["build"]["generated"]
    assert generated["platforms"] == [platform]
    assert sorted(Path(w).name for w in generated["wheels"]) == wheels


def test_linux_zip_wheels_are_manylinux():
    wheels = [n for n in zip_names("linux-x64") if n.endswith(".whl")]
    assert wheels and all(("manylinux" in w and w.endswith("_x86_64.whl")) or w.endswith("-none-any.whl")
                          for w in wheels)
    for package in fetch_wheels.ENGINE:
        for tag in ("cp311-cp311", "cp313-cp313"):
            assert any(Path(w).name.startswith(f"{package}-") and f"-{tag}-" in w for w in wheels), (package, tag)


@pytest.mark.parametrize("platform", PLATFORMS)
def test_zip_validates_with_blender_ext(platform):
    path = zip_path(platform)
    if not path.is_file():
        pytest.fail(f"{path.relative_to(REPO)} is missing: run `make extension`")
    result = subprocess.run(
        [sys.executable, str(build_extension.blender_ext()), "validate",
         "--valid-tags", str(build_extension.valid_tags()), str(path)],
        capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Success parsing TOML" in result.stdout
