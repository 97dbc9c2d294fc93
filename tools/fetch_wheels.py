#!/usr/bin/env python3
"""Download the wheels bundled in the extension and list them in the manifest.

Fetches embreex, xatlas and Dask distributed with its dependencies for every
Python that Blender 4.2+ ships (3.11 for Blender 4.2-5.0, 3.13 for 5.1+) and
every platform in blender_manifest.toml (a pure-Python wheel serves them all),
into wheels/ (gitignored). Files already present are not downloaded again, so
a warm wheels/ works offline. Wheels that are no longer wanted are removed,
then the manifest's ``wheels = [...]`` list is rewritten to exactly the files
in wheels/.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
MANIFEST = REPO / "blender_manifest.toml"
WHEELS_DIR = REPO / "wheels"

# Bundled packages, pinned. numpy is not bundled: Blender ships its own.
ENGINE = {"embreex": "4.4.0.post1", "xatlas": "0.0.11"}

# Dask distributed and what it needs, for the cluster's client process (Blender's own process never imports
# them); the versions of pyproject.toml's [cluster] extra, which cluster workers install (Dask checks that they
# match). About 5 MB per platform.
CLUSTER = {
    "dask": "2026.11.0", "distributed": "2026.11.0", "click": "8.5.1", "cloudpickle": "3.1.3",
    "fsspec": "2026.9.0", "importlib-metadata": "10.2.0", "jinja2": "3.1.6", "lazy-importer": "0.1.0",
    "locket": "1.0.0", "markupsafe": "3.0.4", "msgpack": "1.2.4", "packaging": "26.4", "partd": "1.4.2",
    "psutil": "7.2.2", "pyyaml": "6.0.5", "sortedcontainers": "2.4.0", "tblib": "3.2.2", "toolz": "1.2.0",
    "tornado": "6.6.2", "urllib3": "2.8.1", "zict": "3.0.0", "zipp": "4.1.2",
}

PACKAGES = {**ENGINE, **CLUSTER}

# Blender's Python versions since 4.2.
PYTHONS = ("3.11", "3.13")

# Blender platform -> (pip --platform values, predicate on one wheel platform tag).
# pip does not expand manylinux_2_x tags, so both spellings are given; macOS
# tags are expanded downwards by pip (13_0 also accepts 11_0, 10_14, ...).
PLATFORMS = {
    "linux-x64": (
        ("manylinux_2_28_x86_64", "manylinux2014_x86_64"),
        lambda tag: tag.startswith("manylinux") and tag.endswith("_x86_64"),
    ),
    "windows-x64": (
        ("win_amd64",),
        lambda tag: tag == "win_amd64",
    ),
    "macos-arm64": (
        ("macosx_13_0_arm64",),
        lambda tag: tag.startswith("macosx_") and tag.endswith(("_arm64", "_universal2")),
    ),
    "macos-x64": (
        ("macosx_13_0_x86_64",),
        lambda tag: tag.startswith("macosx_") and tag.endswith(("_x86_64", "_universal2", "_intel")),
    ),
}


def parse_wheel_name(filename: str) -> tuple[str, str, set[str], set[str], set[str]] | None:
    """Return (name, version, python tags, abi tags, platform tags) of a wheel file name."""
    if not filename.endswith(".whl"):
        return None
    parts = filename[: -len(".whl")].split("-")
    if len(parts) not in (5, 6):
        return None
    name, version, python_tag, abi_tag, platform_tag = parts[0], parts[1], parts[-3], parts[-2], parts[-1]
    return (name.lower().replace("_", "-"), version, set(python_tag.split(".")), set(abi_tag.split(".")),
            set(platform_tag.split(".")))


def runs_on(python: str, python_tags: set[str], abi_tags: set[str]) -> bool:
    """Whether a wheel with these tags runs on CPython ``python``: built for it, pure Python 3, or built for
    the stable ABI (abi3) of an earlier CPython."""
    if cpython_tag(python) in python_tags or "py3" in python_tags:
        return True
    minor = int(python.split(".")[1])
    return "abi3" in abi_tags and any(t.startswith("cp3") and t[3:].isdigit() and int(t[3:]) <= minor
                                      for t in python_tags)


def cpython_tag(python: str) -> str:
    return "cp" + python.replace(".", "")


def wheel_matches(filename: str, package: str, python: str, platform: str) -> bool:
    parsed = parse_wheel_name(filename)
    if parsed is None:
        return False
    name, version, python_tags, abi_tags, platform_tags = parsed
    accepts_tag = PLATFORMS[platform][1]
    return (
        name == package
        and version == PACKAGES[package]
        and runs_on(python, python_tags, abi_tags)
        and any(tag == "any" or accepts_tag(tag) for tag in platform_tags)
    )


def wanted(filename: str) -> bool:
    return any(
        wheel_matches(filename, package, python, platform)
        for package in PACKAGES
        for python in PYTHONS
        for platform in PLATFORMS
    )


def present(package: str, python: str, platform: str) -> list[str]:
    if not WHEELS_DIR.is_dir():
        return []
    return sorted(p.name for p in WHEELS_DIR.glob("*.whl") if wheel_matches(p.name, package, python, platform))


def download(packages: list[str], python: str, platform: str) -> None:
    """pip-download wheels for one Python and platform into wheels/ (via a temporary directory)."""
    pip_platforms = PLATFORMS[platform][0]
    with tempfile.TemporaryDirectory(prefix="photon_bake_wheels_") as tmp:
        cmd = [
            sys.executable, "-m", "pip", "download",
            "--only-binary=:all:", "--no-deps",
            "--implementation", "cp",
            "--python-version", python,
            *[arg for tag in pip_platforms for arg in ("--platform", tag)],
            "--dest", tmp,
            *[f"{package}=={PACKAGES[package]}" for package in packages],
        ]
        print("+", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
        WHEELS_DIR.mkdir(exist_ok=True)
        for path in Path(tmp).glob("*.whl"):
            path.replace(WHEELS_DIR / path.name)


def rewrite_manifest(files: list[str]) -> bool:
    """Replace the manifest's ``wheels = [...]`` list; return True if it changed."""
    text = MANIFEST.read_text(encoding="utf-8")
    entries = "".join(f'  "./wheels/{name}",\n' for name in files)
    block = f"wheels = [\n{entries}]"
    new_text, count = re.subn(r"^wheels\s*=\s*\[[^\]]*\]", lambda _: block, text, flags=re.MULTILINE)
    if count != 1:
        raise SystemExit(f"error: expected one 'wheels = [...]' list in {MANIFEST}, found {count}")
    if new_text == text:
        return False
    MANIFEST.write_text(new_text, encoding="utf-8")
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--offline", action="store_true", help="never download; fail if a wheel is missing")
    args = parser.parse_args(argv)

    missing = []
    for python in PYTHONS:
        for platform in PLATFORMS:
            needed = [package for package in PACKAGES if not present(package, python, platform)]
            if needed and not args.offline:
                download(needed, python, platform)
            missing += [(package, python, platform) for package in needed if not present(package, python, platform)]
    if missing:
        for package, python, platform in missing:
            print(f"error: no {package}=={PACKAGES[package]} wheel for Python {python} on {platform}", file=sys.stderr)
        return 1

    for path in sorted(WHEELS_DIR.glob("*.whl")):
        if not wanted(path.name):
            print(f"removing stale wheel {path.name}")
            path.unlink()

    files = sorted(p.name for p in WHEELS_DIR.glob("*.whl"))
    changed = rewrite_manifest(files)
    print(f"{len(files)} wheels in {WHEELS_DIR.relative_to(REPO)}/"
          + ("; blender_manifest.toml updated" if changed else "; blender_manifest.toml up to date"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
