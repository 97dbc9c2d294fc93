"""SIGINT (Ctrl-C) and SIGTERM (a farm's job scheduler) stop a headless bake: a script through the bpy module is
signalled in each pass, with the local pool and with a Dask LocalCluster; it must end within 10 s, by that
signal, with one line that says the bake was interrupted, and leave no worker, no job folder and no lightmap
file behind. (Linux: reads /proc.)"""

from __future__ import annotations

import glob
import importlib.util
import os
import signal
import subprocess
import sys
import time

import pytest

pytestmark = [pytest.mark.blender, pytest.mark.slow,
              pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads processes from /proc")]
HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))

SCRIPT = r"""
import os, sys, tempfile
os.environ["BLENDER_USER_RESOURCES"] = tempfile.mkdtemp(prefix="photon_bake_sig_")
sys.path[:0] = [{repo!r}, {here!r}]
import bpy, addon_utils
assert addon_utils.enable("photon_bake", default_set=True, handle_error=None) is not None
import pb_scenes as S
bpy.ops.wm.read_homefile(use_empty=True)
S.plane("Floor", size=4.0, subdiv=100)  # 20 000 triangles: xatlas takes a few seconds
sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", 'SUN'))
bpy.context.collection.objects.link(sun)
s = bpy.context.scene.photon_bake
s.photons, s.texels_per_unit, s.workers, s.output_dir = 40_000_000, 100.0, 2, {out!r}
s.scheduler = {scheduler!r}
bpy.ops.photon_bake.bake()
print("BAKE RAN TO ITS END", flush=True)
"""

PASS_LINES = {"unwrap": "Unwrapping", "direct": "Direct light", "photons": "Tracing photons",
              "final": "Final gather"}
"""The progress line each pass prints first."""


def processes_with(text: str) -> list[int]:
    """PIDs of the processes whose command line holds ``text``."""
    found = []
    for path in glob.glob("/proc/[0-9]*/cmdline"):
        try:
            with open(path, "rb") as f:
                if text.encode() in f.read():
                    found.append(int(path.split("/")[2]))
        except OSError:
            pass
    return found


def descendants(pid: int) -> set[int]:
    """The PIDs of every process below ``pid``."""
    children: dict[int, list[int]] = {}
    for path in glob.glob("/proc/[0-9]*/stat"):
        try:
            with open(path) as f:
                parent = int(f.read().rpartition(")")[2].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        children.setdefault(parent, []).append(int(path.split("/")[2]))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def alive(pids: set[int]) -> set[int]:
    return {pid for pid in pids if os.path.exists(f"/proc/{pid}") and
            open(f"/proc/{pid}/stat").read().rpartition(")")[2].split()[0] != "Z"}


HAS_DASK = importlib.util.find_spec("distributed") is not None
ON_CLUSTER = pytest.mark.skipif(not HAS_DASK, reason="the cluster extra (Dask) is not installed here")


@pytest.mark.parametrize("during, signum, scheduler", [
    ("unwrap", signal.SIGINT, ""), ("direct", signal.SIGTERM, ""), ("photons", signal.SIGINT, ""),
    ("final", signal.SIGTERM, ""),
    *[pytest.param(during, signum, "local:2", marks=ON_CLUSTER) for during, signum in
      (("unwrap", signal.SIGTERM), ("direct", signal.SIGINT), ("photons", signal.SIGTERM), ("final", signal.SIGINT))]])
def test_a_signal_stops_a_headless_bake_in_every_pass(tmp_path, during, signum, scheduler):
    out = str(tmp_path / "maps") + os.sep
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT.format(repo=REPO, here=HERE, out=out,
                                                                  scheduler=scheduler)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        seen = []
        for line in proc.stdout:  # the progress lines, until the pass has begun
            seen.append(line)
            if PASS_LINES[during] in line:
                break
        else:
            pytest.fail(f"the bake never reached the {during} pass: {''.join(seen)[-2000:]}")
        time.sleep(0.5)
        job_dirs = glob.glob(f"/dev/shm/photon_bake_job_{proc.pid}_*") + glob.glob(f"/tmp/photon_bake_job_{proc.pid}_*")
        assert job_dirs, "no job folder while the bake runs"
        workers = descendants(proc.pid)
        sent = time.monotonic()
        proc.send_signal(signum)
        rest, err = proc.communicate(timeout=30)
        took = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    name = signal.Signals(signum).name
    print(f"{during} {name}: ended {took:.2f} s after the signal")
    assert took < 10, f"{took:.1f} s from {name} to the end"
    assert proc.returncode == -signum, (proc.returncode, err[-2000:])
    assert f"Photon Bake: bake interrupted by {name}; nothing was changed" in err, err[-2000:]
    assert "BAKE RAN TO ITS END" not in rest
    assert not [d for d in job_dirs if os.path.exists(d)], "the job folder was left"
    assert not processes_with(os.path.basename(job_dirs[0])), "a worker was left running"
    deadline = time.monotonic() + 5  # a killed process's children may take a moment to be reaped
    while alive(workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not alive(workers), "a worker or the cluster's client was left running"
    assert not os.path.isdir(out) or not os.listdir(out), "files were written"
