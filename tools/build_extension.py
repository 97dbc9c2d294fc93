#!/usr/bin/env python3
"""Build the Blender extension zips with Blender's own extension tool.

Blender wants ``blender_manifest.toml`` beside ``__init__.py`` at the root of
the source directory, so the package contents (photon_bake/), the manifest,
README.md, LICENSE and wheels/ are staged into a temporary directory first.
The stage is validated, built with ``--split-platforms`` (one zip per platform,
each with only its wheels) and every zip is validated again.

``blender_ext.py`` comes from the installed ``bpy`` wheel; it runs under plain
Python and is the same code as ``blender --command extension build``.
"""

from __future__ import annotations

import argparse
import importlib.util
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGE_DIR = REPO / "photon_bake"
MANIFEST = REPO / "blender_manifest.toml"
STAGED_FILES = ("blender_manifest.toml", "README.md", "LICENSE")
IGNORED = shutil.ignore_patterns("__pycache__", "*.pyc", "*.pyo", ".*")


def bpy_dir() -> Path:
    """The installed bpy package directory, found without importing bpy."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit(f"error: bpy is not installed for {sys.executable} (run `make venv`)")
    return Path(next(iter(spec.submodule_search_locations)))


def _bpy_script(relative: str) -> Path:
    matches = sorted(bpy_dir().glob(f"*/scripts/{relative}"))
    if not matches:
        raise SystemExit(f"error: {relative} not found in {bpy_dir()}")
    return matches[-1]


def blender_ext() -> Path:
    """Path of Blender's ``blender_ext.py`` inside the bpy wheel."""
    return _bpy_script("addons_core/bl_pkg/cli/blender_ext.py")


def valid_tags() -> Path:
    """Blender's tag list, passed as Blender's ``--command extension`` does."""
    return _bpy_script("modules/_bpy_internal/extensions/tags.py")


def run_blender_ext(*args: str | Path) -> None:
    cmd = [sys.executable, str(blender_ext()), *map(str, args)]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def validate(path: Path) -> None:
    run_blender_ext("validate", "--valid-tags", valid_tags(), path)


def manifest() -> dict:
    with MANIFEST.open("rb") as f:
        return tomllib.load(f)


def stage(dest: Path) -> None:
    """Copy everything the extension ships into ``dest``."""
    shutil.copytree(PACKAGE_DIR, dest, dirs_exist_ok=True, ignore=IGNORED)
    for name in STAGED_FILES:
        shutil.copy2(REPO / name, dest / name)
    wheels = manifest().get("wheels", [])
    missing = [w for w in wheels if not (REPO / w).is_file()]
    if missing:
        raise SystemExit(f"error: {len(missing)} wheels listed in the manifest are missing, e.g. {missing[0]} "
                         "(run `make wheels`)")
    if wheels:
        shutil.copytree(REPO / "wheels", dest / "wheels", ignore=IGNORED)


def build(output_dir: Path, split_platforms: bool = True) -> list[Path]:
    data = manifest()
    output_dir.mkdir(parents=True, exist_ok=True)
    for old in output_dir.glob(f"{data['id']}-*.zip"):
        old.unlink()
    with tempfile.TemporaryDirectory(prefix="photon_bake_stage_") as tmp:
        source = Path(tmp) / data["id"]
        stage(source)
        validate(source)
        run_blender_ext("build", "--valid-tags", valid_tags(), "--source-dir", source,
                        "--output-dir", output_dir.resolve(),
                        *(["--split-platforms"] if split_platforms else []))
    zips = sorted(output_dir.glob(f"{data['id']}-{data['version']}*.zip"))
    if not zips:
        raise SystemExit(f"error: blender_ext.py build wrote no zip into {output_dir}")
    for path in zips:
        validate(path)
    return zips


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output-dir", type=Path, default=REPO / "dist")
    parser.add_argument("--no-split-platforms", dest="split_platforms", action="store_false",
                        help="build one zip holding every platform's wheels")
    args = parser.parse_args(argv)
    for path in build(args.output_dir, args.split_platforms):
        print(path.resolve())
    return 0


if __name__ == "__main__":
    sys.exit(main())
