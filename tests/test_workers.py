"""Worker processes: determinism across worker counts, failures and crashes as clear errors (naming the object
for xatlas), cancellation, and the bpy-free engine."""

from __future__ import annotations

import pathlib
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from analytic_scenes import box_mesh, normal_bound
from photon_bake.engine import workers
from photon_bake.engine.bake import BakeJob, bake
from photon_bake.engine.errors import BakeCancelled, BakeError, WorkerError
from photon_bake.engine.scene import PointLight, Scene
from photon_bake.engine.settings import BakeSettings

REPO = pathlib.Path(__file__).resolve().parents[1]


def small_scene():
    box = box_mesh("box", 1.0, albedo=(0.7, 0.6, 0.5), emission=0.0)
    return Scene([box], [PointLight((0.1, 0.2, 0.3), 20.0)])


def test_same_seed_gives_the_same_maps_with_one_and_two_workers(seed):
    settings = dict(photons=150_000, seed=seed, texels_per_unit=8, batch_photons=16384)
    one = bake(small_scene(), BakeSettings(workers=1, **settings)).lightmaps[0].pixels
    two = bake(small_scene(), BakeSettings(workers=2, **settings)).lightmaps[0].pixels
    np.testing.assert_allclose(one, two, rtol=1e-5, atol=1e-7)


def test_different_seeds_give_different_noise(seed):
    # the pure histogram: its texels are independent, which the standard error below assumes (the final gather's
    # texels share photon lookups, so their errors are correlated)
    settings = dict(photons=100_000, texels_per_unit=8, workers=1, batch_photons=16384, gather="NONE")
    a = bake(small_scene(), BakeSettings(seed=seed, **settings)).lightmaps[0]
    b = bake(small_scene(), BakeSettings(seed=seed + 1, **settings)).lightmaps[0]
    assert np.abs(a.pixels - b.pixels)[a.covered].max() > 0
    # ... but the same estimate: the mean difference of two independent bakes over n texels has a standard
    # error of about sqrt(Σ (a − b)²) / n at this photon count; the means must agree within normal_bound(3)
    # of them (≈ 5.3 per channel, 1e-6 false alarms for the three)
    diff = (a.pixels - b.pixels)[a.covered].astype(np.float64)
    assert np.all(np.abs(diff.mean(axis=0)) < normal_bound(3) * np.sqrt((diff**2).sum(axis=0)) / len(diff))


def test_a_failing_worker_becomes_a_clear_error(monkeypatch):
    monkeypatch.setattr(workers, "_BOOT", "import sys; sys.stderr.write('disk on fire\\n'); sys.exit(3)")
    with pytest.raises(WorkerError, match=r"exit code 3:\ndisk on fire"):
        bake(small_scene(), BakeSettings(photons=10_000, workers=2, texels_per_unit=4))


def test_a_worker_killed_mid_bake_becomes_an_error_not_a_hang(monkeypatch):
    monkeypatch.setattr(workers, "_BOOT", "import os, signal; os.kill(os.getpid(), signal.SIGKILL)")
    started = time.monotonic()
    with pytest.raises(WorkerError, match="exit code -9"):
        bake(small_scene(), BakeSettings(photons=10_000, workers=1, texels_per_unit=4))
    assert time.monotonic() - started < 30


def test_a_worker_that_finished_but_does_not_exit_is_stopped(monkeypatch, tmp_path):
    """A worker that printed its last line but hangs (e.g. in library teardown) must not hang the bake; one whose
    output ends without that line is a failure."""
    monkeypatch.setattr(workers._Worker, "EXIT_GRACE_S", 0.5)
    done = "import json, os, time; print(json.dumps({'done': True}), flush=True); os.close(1); time.sleep(60)"
    silent = "import os, time; os.close(1); time.sleep(60)"
    started = time.monotonic()
    monkeypatch.setattr(workers, "_BOOT", done)
    workers._run_pool([["x"], ["y"]], str(tmp_path), lambda worker, event: None, None)
    monkeypatch.setattr(workers, "_BOOT", silent)
    with pytest.raises(WorkerError, match="photon worker 0 failed"):
        workers._run_pool([["x"]], str(tmp_path), lambda worker, event: None, None)
    assert time.monotonic() - started < 20


def test_cancel_stops_the_workers_promptly():
    job = BakeJob(small_scene(), BakeSettings(photons=50_000_000, workers=2, texels_per_unit=4,
                                             batch_photons=16384))
    job.start()
    deadline = time.monotonic() + 60
    while job.fraction < 0.12 and time.monotonic() < deadline:  # wait until tracing has started
        time.sleep(0.05)
    cancelled_at = time.monotonic()
    job.cancel()
    with pytest.raises(BakeCancelled):
        job.result(timeout=30)
    assert time.monotonic() - cancelled_at < 10
    assert not any(t.name == "photon_bake" for t in threading.enumerate())


def test_engine_imports_no_bpy():
    modules = ", ".join(f"photon_bake.engine.{p.stem}" for p in (REPO / "photon_bake" / "engine").glob("*.py"))
    code = f"import sys; import {modules}; assert 'bpy' not in sys.modules, 'bpy was imported'"
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True)
    offenders = [p.name for p in (REPO / "photon_bake" / "engine").glob("*.py")
                 if any(line.strip().startswith(("import bpy", "from bpy")) for line in p.read_text().splitlines())]
    assert offenders == []


def test_a_crash_while_unwrapping_names_the_object(monkeypatch):
    """xatlas can segfault on some meshes; the error must say which object and what to do."""
    boot = ("import sys, json, os, signal; args = sys.argv[2:]; "
            "print(json.dumps({'start': int(args[3].split(',')[0])}), flush=True) if args[0] == 'unwrap' else None; "
            "os.kill(os.getpid(), signal.SIGSEGV)")
    monkeypatch.setattr(workers, "_BOOT", boot)
    with pytest.raises(BakeError, match=r"Unwrapping object 'box' crashed xatlas .*Unwrap = Existing"):
        bake(small_scene(), BakeSettings(photons=10_000, workers=1, texels_per_unit=4))
