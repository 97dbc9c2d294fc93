#!/usr/bin/env python3
"""The real-Blender tier's checks, run inside the trixie chroot under Xvfb by tests/real_blender/run.sh.

  python3 tests/real_blender/tier.py run ZIP OUT_DIR                (inside the chroot: install, headless, CLI, UI)
  python3 tests/real_blender/tier.py compare OUT_DIR REF_JSON       (on the host, after the bpy-module bake)

Each check prints one line, ``PASS <name>: <figures>`` or ``FAIL <name>: <why>``, and is recorded in
OUT_DIR/results_<part>.json; the exit code is 1 when any check failed. Work files live in a fresh folder under /tmp
(the chroot's per-run tmpfs), including Blender's user folder (``BLENDER_USER_RESOURCES``). Standard library only.
"""

from __future__ import annotations

import array
import json
import os
import re
import shutil
import subprocess
import sys
import time

from bl_tier import BAKED, maps_dir  # this folder is sys.path[0]; bl_tier imports bpy only inside Blender

HERE = os.path.dirname(os.path.abspath(__file__))
BL_TIER = os.path.join(HERE, "bl_tier.py")
BL_UI = os.path.join(HERE, "bl_ui.py")

PHOTONS = int(os.environ.get("PHOTON_BAKE_TIER_PHOTONS", "500000"))  # headless and CLI bakes
UI_PHOTONS = int(os.environ.get("PHOTON_BAKE_TIER_UI_PHOTONS", "5000000"))  # long enough to watch and cancel
TEXELS = 128.0  # texels per metre: about 72 x 72 texels per wall
# Two bakes of one file with the same seed and settings on this machine compute the same maps, whichever of the
# two Blenders bakes it (real 4.3.2: Python 3.13, numpy 2.2.4; the bpy module 4.5.4: Python 3.11, numpy 1.26.4):
# - batch or chunk i of every pass draws random stream (seed, i) from SFC64, whose bits every numpy version keeps,
#   and both bakes run one worker per core of this machine;
# - embreex 4.4.0 and xatlas 0.0.11 are the same releases in both (their cp311 and cp313 wheels).
# Only float rounding may differ. Batches and chunks go to whichever worker is free, and each worker rounds the sum
# of what it traced to float32 once, when it hands its tally over. The summed terms are never negative, so a merged
# sum is within U = 2^-24 (float32's unit roundoff) of the exact sum, relative, however the work was grouped. On its
# longest path a texel's value goes through 6 such roundings: the direct light's weighted sum and its weight sum,
# the float32 irradiance that the final gather reads, the final gather's weighted sum and weight sum, and the
# float32 map (the float64 arithmetic between them adds about 1e-16). So two bakes agree within 2 x 6 U per texel,
# relative; a real difference is far larger (one photon landing in another texel moves it by 1e-3 or more) and
# means the Blenders read the scene differently or a result depends on the interpreter.
# That holds for the raw bake, the light the passes traced and gathered (its file beside each map). The post-passes
# then amplify those roundings and add their own, which numpy's versions round differently (float32 exp, sums in
# SIMD order): the denoiser's weight of a pair of texels whose light is (nearly) noise-free turns on a difference
# of a few U, and the seam solve stops after the iteration whose residual first falls below its tolerance. Between
# the two Blenders their maps were seen 1.6e-4 apart, relative; a bound of 1e-3 keeps a margin and stays under
# what one photon landing in another texel changes.
UNIT_ROUNDOFF = 2.0 ** -24
MAP_ROUNDING = 2 * 6 * UNIT_ROUNDOFF
POST_ROUNDING = 1e-3

RESULTS: list[dict] = []
WORK = "/tmp/photon_bake_tier"


def check(name: str, ok: bool, figures: str) -> bool:
    RESULTS.append({"name": name, "ok": bool(ok), "figures": figures})
    print(f"{'PASS' if ok else 'FAIL'} {name}: {figures}", flush=True)
    return ok


def run(cmd, timeout=300, **kw):
    """Run ``cmd``; returns (rc, stdout, stderr, seconds)."""
    t0 = time.monotonic()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL, **kw)
        rc, out, err = p.returncode, p.stdout, p.stderr
    except subprocess.TimeoutExpired as exc:
        rc, out, err = 124, exc.stdout or "", (exc.stderr or "") + f"\n(timed out after {timeout} s)"
        out = out.decode() if isinstance(out, bytes) else out
        err = err.decode() if isinstance(err, bytes) else err
    return rc, out, err, time.monotonic() - t0


def save_log(out_dir, name, cmd, rc, out, err):
    with open(os.path.join(out_dir, f"{name}.log"), "w") as f:
        f.write(f"$ {' '.join(cmd)}\nexit code {rc}\n--- stdout\n{out}\n--- stderr\n{err}\n")


def load_json(path):
    with open(path) as f:
        return json.load(f)


def tail(text, n=3):
    lines = [line for line in text.strip().splitlines() if line.strip()]
    return " | ".join(lines[-n:])


def baked_line(out):
    m = re.search(r"Baked (\d+) lightmap\(s\), ([\d,]+) photons in ([\d.]+) s", out)
    return (int(m.group(1)), int(m.group(2).replace(",", "")), float(m.group(3))) if m else None


def blender_env(user_dir):
    env = dict(os.environ)
    env["BLENDER_USER_RESOURCES"] = user_dir
    return env


# ------------------------------------------------------------------------------------------------ checks of a bake

def check_baked(name: str, data: dict, photons: int, lightmaps_dir: str) -> bool:
    """What a saved (or live) bake must hold: stats, 7 float EXR lightmaps with finite positive values, the
    lightmap UV map, per-object material copies whose emission reads the map through that UV map."""
    problems = []
    if not data.get("has_stats") or data.get("stat_photons", 0) < photons or data.get("stat_objects") != 7:
        problems.append(f"stats: has_stats={data.get('has_stats')} photons={data.get('stat_photons')} "
                        f"objects={data.get('stat_objects')}")
    floor = None
    for ob in BAKED:
        e = (data.get("objects") or {}).get(ob)
        img = e and e.get("image")
        if not img:
            problems.append(f"{ob}: no lightmap image")
            continue
        if e["uv_layers"] != ["PhotonBake"]:
            problems.append(f"{ob}: UV maps {e['uv_layers']}")
        if not (img["is_float"] and img["source"] == 'FILE' and img["file_exists"]
                and img["filepath"].endswith(".exr") and img["colorspace"] == "Linear Rec.709"):
            problems.append(f"{ob}: image {img}")
        if lightmaps_dir and not os.path.isfile(os.path.join(lightmaps_dir, f"{ob}_PhotonBake.exr")):
            problems.append(f"{ob}: no {ob}_PhotonBake.exr in {lightmaps_dir}")
        sm = e.get("surface_mean_rgb") or [0, 0, 0]
        if not (img["finite"] and img["min"] >= 0 and min(sm) > 0 and max(sm) < 10):
            problems.append(f"{ob}: values min={img['min']} max={img['max']} surface mean={sm}")
        for sl in e["slots"]:
            if not (sl["link"] == 'OBJECT' and (sl["material"] or "").endswith(f"[PhotonBake {ob}]")
                    and sl["tex_image"] == img["name"] and sl["uv_map"] == "PhotonBake"
                    and sl["surface_from"] in ("EMISSION", "ADD_SHADER")):
                problems.append(f"{ob}: material slot {sl}")
        if ob == "floor":
            floor = sm
    lm = data.get("objects", {}).get("light")
    figures = (f"{data.get('stat_photons', 0):,.0f} photons, {data.get('stat_photons_per_second', 0):,.0f} "
               f"photons/s, {data.get('stat_texels', 0):,.0f} texels, {data.get('stat_workers', 0):.0f} workers, "
               f"bake {data.get('stat_seconds_total', 0):.2f} s; 7 EXR maps, UV 'PhotonBake', materials wired")
    if floor:
        figures += f"; floor surface mean E/pi = ({floor[0]:.4f}, {floor[1]:.4f}, {floor[2]:.4f})"
    if lm is not None:
        problems.append("the light quad got a lightmap")
    return check(name, not problems, figures if not problems else "; ".join(problems[:6]))


def inspect_file(blender_cmd, blend, json_path, env):
    rc, out, err, secs = run([*blender_cmd, "-b", blend, "--python-exit-code", "1", "--python", BL_TIER, "--",
                              "inspect", json_path], env=env)
    if rc != 0 or not os.path.isfile(json_path):
        return None, f"inspect exited {rc}: {tail(err or out)}"
    return load_json(json_path), ""


# ------------------------------------------------------------------------------------------------ headless steps

def step_install(zip_path, out_dir, env, user):
    local_zip = os.path.join(WORK, os.path.basename(zip_path))
    shutil.copy2(zip_path, local_zip)
    cmd = ["blender", "--command", "extension", "install-file", "-r", "user_default", "-e", local_zip]
    rc, out, err, secs = run(cmd, env=env)
    save_log(out_dir, "install", cmd, rc, out, err)
    check("install", rc == 0 and 'Installed "photon_bake"' in out,
          f"`blender --command extension install-file -r user_default -e {os.path.basename(zip_path)}` "
          f"exit {rc} in {secs:.1f} s: {tail(out, 1)}")

    probe = r"""
import bpy, sys, os, json, importlib, subprocess
import numpy
mod = sys.modules.get("bl_ext.user_default.photon_bake")
info = {"enabled": "bl_ext.user_default.photon_bake" in bpy.context.preferences.addons,
        "module": getattr(mod, "__file__", None), "python": sys.version.split()[0],
        "executable": sys.executable, "numpy": numpy.__version__, "blender": bpy.app.version_string,
        "operator": bpy.ops.photon_bake.bake.get_rna_type().name}
for name in ("embreex", "xatlas"):
    m = importlib.import_module(name)
    info[name] = m.__file__
# the same interpreter without the extension's folder on sys.path: the system Python has neither package
code = "import importlib.util as u; print(u.find_spec('embreex') is None and u.find_spec('xatlas') is None)"
info["system_python_lacks_them"] = subprocess.run([sys.executable, "-I", "-c", code], capture_output=True,
                                                  text=True).stdout.strip() == "True"
print("TIERJSON" + json.dumps(info))
"""
    cmd = ["blender", "-b", "--python-exit-code", "1", "--python-expr", probe]
    rc, out, err, secs = run(cmd, env=env)
    save_log(out_dir, "install_probe", cmd, rc, out, err)
    m = re.search(r"^TIERJSON(.*)$", out, re.M)
    info = json.loads(m.group(1)) if m else {}
    site = os.path.join(user, "extensions", ".local", "lib", "python3.13", "site-packages") + os.sep
    tags = {}
    for name in ("embreex", "xatlas"):
        wheel = [d for d in os.listdir(site) if d.startswith(name + "-") and d.endswith(".dist-info")] \
            if os.path.isdir(site) else []
        if wheel:
            with open(os.path.join(site, wheel[0], "WHEEL")) as f:
                tags[name] = [line.split(":", 1)[1].strip() for line in f if line.startswith("Tag:")]
    ok = (rc == 0 and info.get("enabled") and (info.get("module") or "").startswith(
        os.path.join(user, "extensions", "user_default", "photon_bake")) and
        all((info.get(n) or "").startswith(site) for n in ("embreex", "xatlas")) and
        info.get("system_python_lacks_them") and all(any(t.startswith("cp313-") for t in tags.get(n, []))
                                                      for n in ("embreex", "xatlas")))
    check("bundled wheels", ok,
          f"Blender {info.get('blender')}, Python {info.get('python')} ({info.get('executable')}), numpy "
          f"{info.get('numpy')}; add-on enabled as bl_ext.user_default.photon_bake; embreex from "
          f"{(info.get('embreex') or '?').replace(user, '$BLENDER_USER_RESOURCES')}, xatlas from "
          f"{(info.get('xatlas') or '?').replace(user, '$BLENDER_USER_RESOURCES')}, wheel tags "
          f"{[t for v in tags.values() for t in v]}; system Python has neither: "
          f"{info.get('system_python_lacks_them')}" if ok else f"exit {rc}: {info or tail(err or out)}")


def step_scenes(out_dir, env):
    scenes = os.path.join(WORK, "scenes")
    cmd = ["blender", "-b", "--python-exit-code", "1", "--python", BL_TIER, "--", "scenes", scenes, str(PHOTONS),
           str(TEXELS)]
    rc, out, err, secs = run(cmd, env=env)
    save_log(out_dir, "scenes", cmd, rc, out, err)
    ok = rc == 0 and all(os.path.isfile(os.path.join(scenes, f)) for f in ("cornell.blend", "nolight.blend"))
    if ok:
        shutil.copy2(os.path.join(scenes, "cornell.blend"), os.path.join(out_dir, "cornell_unbaked.blend"))
    check("scenes", ok, f"Cornell box (tools/demo.py build_cornell_box, {PHOTONS:,} photons, {TEXELS:g} texels/m, "
          f"seed 7) and a scene without lights, built in real Blender in {secs:.1f} s" if ok
          else f"exit {rc}: {tail(err or out)}")
    return scenes


def fresh_copy(scenes, name, sub):
    d = os.path.join(WORK, sub)
    os.makedirs(d, exist_ok=True)
    dst = os.path.join(d, name)
    shutil.copy2(os.path.join(scenes, name), dst)
    return dst


def headless_bake(scenes, out_dir, env, name, label, cmd_of, shown, need):
    """Bake a fresh copy of the Cornell box with ``cmd_of(blend)``, then reopen the saved file in another
    Blender process and check what it holds."""
    blend = fresh_copy(scenes, "cornell.blend", name)
    cmd = cmd_of(blend)
    rc, out, err, secs = run(cmd, env=env, cwd=os.path.dirname(blend))
    save_log(out_dir, name, cmd, rc, out, err)
    b = baked_line(out)
    check(label, rc == 0 and b is not None and b[0] == 7 and need in out,
          f"`{shown}` exit {rc}, {b[1]:,} photons baked in {b[2]:.1f} s ({b[1] / max(b[2], 1e-9):,.0f} photons/s "
          f"end to end), Blender process {secs:.1f} s" if b else f"exit {rc}: {tail(err or out)}")
    data, why = inspect_file(["blender"], blend, os.path.join(out_dir, f"{name}.json"), env)
    if data is None:
        return check(f"{label}: .blend reopened", False, why)
    check_baked(f"{label}: .blend reopened", data, PHOTONS, os.path.join(os.path.dirname(blend), "lightmaps"))
    return data


def step_operator(scenes, out_dir, env):
    expr = "import bpy; bpy.ops.photon_bake.bake(); bpy.ops.wm.save_mainfile()"
    return headless_bake(scenes, out_dir, env, "operator", "headless operator",
                         lambda blend: ["blender", "-b", blend, "--python-exit-code", "1", "--python-expr", expr],
                         f'blender -b cornell.blend --python-exit-code 1 --python-expr "{expr}"', "Saved")


def step_cli(scenes, out_dir, env):
    return headless_bake(scenes, out_dir, env, "cli", "CLI",
                         lambda blend: ["blender", "--command", "photon_bake", blend, "--save"],
                         "blender --command photon_bake cornell.blend --save", "Photon Bake: saved")


def expect_failure(name, cmd, out_dir, log, env, rc_wanted, pattern):
    """Run ``cmd``; it must exit ``rc_wanted`` with a line matching ``pattern`` on stderr."""
    rc, out, err, _secs = run(cmd, env=env)
    save_log(out_dir, log, cmd, rc, out, err)
    m = re.search(pattern, err, re.M | re.I)
    check(name, rc == rc_wanted and m is not None,
          f"exit {rc}, stderr: {m.group(0).strip()!r}" if m else f"exit {rc}, stderr: {tail(err)!r}")


def step_failures(scenes, out_dir, env):
    blend = fresh_copy(scenes, "nolight.blend", "fail")
    expect_failure("no-light scene, operator", ["blender", "-b", blend, "--python-exit-code", "1", "--python-expr",
                                                "import bpy; bpy.ops.photon_bake.bake()"],
                   out_dir, "fail_operator", env, 1, r"^.*no light.*$")
    expect_failure("no-light scene, CLI", ["blender", "--command", "photon_bake", blend],
                   out_dir, "fail_cli", env, 1, r"^photon_bake: error: .*no light.*$")
    expect_failure("CLI bad argument", ["blender", "--command", "photon_bake", blend, "--method", "BOGUS"],
                   out_dir, "fail_cli_args", env, 2, r"^.*--method: invalid choice.*$")


INTERRUPT_PHOTONS = 40_000_000  # a bake of about a minute: the signal comes long before its end


def descendants(pid):
    """The PIDs of every process below ``pid`` (from /proc)."""
    children = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    children.setdefault(int(f.read().rpartition(")")[2].split()[1]), []).append(int(entry))
            except (OSError, ValueError, IndexError):
                pass
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def running(pids):
    alive = set()
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rpartition(")")[2].split()[0] != "Z":
                    alive.add(pid)
        except OSError:
            pass
    return alive


def step_interrupt(scenes, out_dir, env):
    """Ctrl-C (SIGINT) to ``blender --command photon_bake`` in the photon pass, with this computer's workers and
    with a Dask LocalCluster (the bundled Dask wheels, in the client process Blender starts): it must end within
    10 s with exit code 130 and one line saying so, leaving no worker, no job folder and no lightmap."""
    for scheduler in ("", "local:2"):
        name = "CLI Ctrl-C" + (f" on --scheduler {scheduler}" if scheduler else "")
        blend = fresh_copy(scenes, "cornell.blend", "interrupt" + scheduler.replace(":", ""))
        maps = os.path.join(os.path.dirname(blend), "lightmaps")
        cmd = ["blender", "--command", "photon_bake", blend, "--photons", str(INTERRUPT_PHOTONS), "--output", maps]
        cmd += ["--scheduler", scheduler] if scheduler else []
        proc = subprocess.Popen(cmd, env=env, cwd=os.path.dirname(blend), stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        seen, took, workers, jobs, err = [], None, set(), [], ""
        try:
            for line in proc.stdout:
                seen.append(line)
                if "Tracing photons" in line:
                    break
            time.sleep(1.0)
            workers = descendants(proc.pid)
            jobs = [os.path.join(d, e) for d in ("/dev/shm", "/tmp") if os.path.isdir(d) for e in os.listdir(d)
                    if e.startswith(f"photon_bake_job_{proc.pid}_")]
            sent = time.monotonic()
            proc.send_signal(2)  # SIGINT
            rest, err = proc.communicate(timeout=60)
            took = time.monotonic() - sent
            seen.append(rest)
        except subprocess.TimeoutExpired:
            proc.kill()
            rest, err = proc.communicate()
        save_log(out_dir, "interrupt" + scheduler.replace(":", ""), cmd, proc.returncode, "".join(seen), err)
        deadline = time.monotonic() + 5
        while running(workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = running(workers)
        said = "Photon Bake: bake interrupted by SIGINT; nothing was changed" in err
        ok = (took is not None and took < 10 and proc.returncode == 130 and said and bool(workers) and not left
              and bool(jobs) and not any(os.path.exists(j) for j in jobs)
              and not (os.path.isdir(maps) and os.listdir(maps)))
        check(name, ok, f"exit {proc.returncode} {took:.2f} s after SIGINT, {len(workers)} processes below Blender "
              f"all gone, job folder removed, no map written" if ok else
              f"exit {proc.returncode} after {took} s, line said: {said}, processes left: {sorted(left)}, job "
              f"folders {jobs}: {tail(err)}")


STAIRCASE_GLB = os.path.join(os.environ.get("PHOTON_BAKE_TIER_SCENES", "/scenes"),
                             "wooden-staircase", "wooden_staircase.glb")
STAIRCASE_LIT_SHARE = 0.95
"""Share of the far wall's visible points, seen from behind, that must show light: with Lit Side Front 17 of 75
did (the points whose pixels reach into lit faces beside them), with Auto all 75."""


def step_staircase(out_dir, env):
    """The wooden staircase through Blender's glTF importer, baked and rendered with its lightmaps: the far
    stairwell wall, whose normals face away from the camera, shows light (Lit Side Auto, and materials that show
    the map on both sides)."""
    if not os.path.isfile(STAIRCASE_GLB):
        print(f"SKIP staircase: {STAIRCASE_GLB} is missing (run.sh binds ../shared/scenes there)", flush=True)
        return None
    work = os.path.join(WORK, "staircase")
    cmd = ["blender", "-b", "--python-exit-code", "1", "--python", BL_TIER, "--", "staircase", STAIRCASE_GLB, work]
    rc, out, err, secs = run(cmd, timeout=900, env=env)
    save_log(out_dir, "staircase", cmd, rc, out, err)
    result = load_json(os.path.join(work, "staircase.json")) if rc == 0 else None
    if result is None:
        return check("staircase far wall", False, f"exit {rc}: {tail(err or out)}")
    subprocess.run(["convert", os.path.join(work, "staircase.png"), "-colors", "256", "-strip",
                    os.path.join(out_dir, "staircase.png")], check=True)  # PNG8, for the README
    seen, lit = result["seen"], result["lit"]
    return check("staircase far wall", seen >= 30 and lit >= STAIRCASE_LIT_SHARE * seen,
                 f"{lit} of {seen} points of Wallpaper_211 seen from behind are lit in the render "
                 f"(staircase.png); {result['flipped_m2']:.0f} m² baked from behind; {result['message']}; "
                 f"Blender {secs:.0f} s")


# ------------------------------------------------------------------------------------------------ the UI

class UI:
    """Blender's UI under Xvfb, driven by xdotool; bl_ui.py reports its state in DIR/state.json."""

    def __init__(self, blend, out_dir, env):
        self.dir = os.path.dirname(blend)
        self.out_dir = out_dir
        self.shots = os.path.join(out_dir, "ui")
        os.makedirs(self.shots, exist_ok=True)
        self.log = open(os.path.join(out_dir, "ui_blender.log"), "w")
        self.proc = subprocess.Popen(["blender", blend, "--python", BL_UI, "--", self.dir], stdout=self.log,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
        self.n_commands = 0
        self.screen_h = 900

    def state(self):
        try:
            with open(os.path.join(self.dir, "state.json")) as f:
                return json.load(f)
        except (OSError, ValueError):
            return {}

    def wait(self, pred, timeout, step=0.1):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            s = self.state()
            if s and pred(s):
                return s
            if self.proc.poll() is not None:
                return None
            time.sleep(step)
        return None

    def command(self, cmd):
        with open(os.path.join(self.dir, "commands.txt"), "a") as f:
            f.write(cmd + "\n")
        self.n_commands += 1
        n = self.n_commands
        return self.wait(lambda s: len(s.get("commands_done", [])) >= n, 30)

    def xdo(self, *args):
        subprocess.run(["xdotool", *map(str, args)], check=True, timeout=20)

    def shot(self, name, crop=None):
        """Screenshot of the real screen (ImageMagick), optionally cropped to (x, y, w, h) in X coordinates."""
        path = os.path.join(self.shots, name)
        subprocess.run(["import", "-window", "root", path], check=True, timeout=30)
        if crop:
            x, y, w, h = crop
            subprocess.run(["convert", path, "-crop", f"{w}x{h}+{x}+{y}", "+repage", path], check=True, timeout=30)
        return path

    def x_rect(self, area):
        """An area's rectangle in X coordinates (origin top-left)."""
        return area["x"], self.screen_h - (area["y"] + area["height"]), area["width"], area["height"]

    def probe(self, x, y):
        """Hover (x, y) and press Ctrl+C: over an operator button Blender copies its Python command."""
        n = len(self.state().get("probes", []))
        self.xdo("mousemove", x, y, "key", "ctrl+c")
        s = self.wait(lambda s: len(s.get("probes", [])) > n, 3, 0.03)
        return s["probes"][-1]["clipboard"] if s else None

    def find_button(self, region, command):
        """Screen position of the button whose Python command starts with ``command``, by probing upwards
        from the bottom of ``region`` (Blender coordinates x, y, w, h) every 10 px, then narrowing it down."""
        rx, ry, rw, rh = region
        x = rx + rw // 4
        probes = 0
        for yb in range(ry + 6, ry + rh - 6, 10):
            probes += 1
            clip = self.probe(x, self.screen_h - yb)
            if clip and clip.startswith(command):
                lo = hi = yb
                while (self.probe(x, self.screen_h - (lo - 2)) or "").startswith(command) and lo - 2 > ry:
                    lo -= 2
                    probes += 1
                while (self.probe(x, self.screen_h - (hi + 2)) or "").startswith(command) and hi + 2 < ry + rh:
                    hi += 2
                    probes += 1
                return x, self.screen_h - (lo + hi) // 2, probes
        return None, None, probes

    def children(self):
        """(pid, exe, cmdline) of Blender's child processes (the bake workers)."""
        out = []
        for p in os.listdir("/proc"):
            if not p.isdigit():
                continue
            try:
                with open(f"/proc/{p}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
                if ppid != self.proc.pid:
                    continue
                exe = os.readlink(f"/proc/{p}/exe")
                with open(f"/proc/{p}/cmdline", "rb") as f:
                    cmd = f.read().split(b"\0")
                out.append((int(p), exe, [c.decode(errors="replace") for c in cmd[:3]]))
            except (OSError, ValueError, IndexError):
                continue
        return out

    def close(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()


def watch_bake(ui, prefix, panel_crop, until_progress=None, max_shots=6):
    """Screenshots of the panel while the bake runs (or until ``until_progress``); returns (shots, workers)."""
    shots, workers = [], []
    t_next = 0.0
    while True:
        s = ui.state()
        if not s.get("running") or (until_progress is not None and s.get("progress", 0) >= until_progress):
            return shots, workers, s
        if not workers:
            workers = ui.children()
        if time.monotonic() >= t_next and len(shots) < max_shots and s.get("progress", 0) > 0.05:
            before = s.get("progress", 0)
            path = ui.shot(f"{prefix}_{len(shots)}.png", panel_crop)
            after = ui.state().get("progress", before)
            shots.append((path, before, after, s.get("status", "")))
            t_next = time.monotonic() + 0.5
        if ui.proc.poll() is not None:
            return shots, workers, s
        time.sleep(0.1)


def same_image(a, b):
    r = subprocess.run(["compare", "-metric", "AE", a, b, "null:"], capture_output=True, text=True, timeout=30)
    return r.stderr.strip().split()[0:1] == ["0"]


def wall_colours(path, width, height):
    """Mean RGB of the whole picture and of two strips at mid-height where the camera view shows the red (left)
    and the green (right) wall."""
    w, h = int(width * 0.14), int(height * 0.3)
    return (image_means(path), image_means(path, f"{w}x{h}+{int(width * 0.04)}+{h}"),
            image_means(path, f"{w}x{h}+{int(width * 0.82)}+{h}"))


def shows_lightmaps(colours):
    full, left, right = colours
    return sum(full) / 3 > 0.05 and left[0] > 2 * left[1] and right[1] > 1.2 * right[0]  # warm light: G/R < 2


def settle_viewport(ui, crop, timeout=300):
    """Screenshot the viewport every 2 s until it shows the lightmapped box (a red wall on the left, a green one
    on the right: Solid mode is grey) in two identical shots in a row. EEVEE compiles its shaders first, which
    blocks Blender's UI for a minute on llvmpipe with a cold shader cache. Returns (path, seconds, settled)."""
    t0 = time.monotonic()
    prev = None
    i = 0
    while True:
        path = ui.shot(f"viewport_{i % 2}.png", crop)
        if prev is not None and shows_lightmaps(wall_colours(path, crop[2], crop[3])) and same_image(path, prev):
            return path, time.monotonic() - t0, True
        if time.monotonic() - t0 > timeout or ui.proc.poll() is not None:
            return path, time.monotonic() - t0, False
        prev = path
        i += 1
        time.sleep(2)


def image_means(path, crop_spec=None):
    args = ["convert", path] + (["-crop", crop_spec, "+repage"] if crop_spec else []) + \
        ["-format", "%[fx:mean.r] %[fx:mean.g] %[fx:mean.b]", "info:"]
    r = subprocess.run(args, capture_output=True, text=True, timeout=30)
    return [float(v) for v in r.stdout.split()]


def step_ui(scenes, out_dir, env):
    """The UI check: Blender with its window under Xvfb, driven only by real X events (see ``UI``)."""
    blend = fresh_copy(scenes, "cornell.blend", "ui")
    set_photons = (f"import bpy; bpy.context.scene.photon_bake.photons = {UI_PHOTONS}; "
                   "bpy.ops.wm.save_mainfile()")
    run(["blender", "-b", blend, "--python-expr", set_photons], env=env)
    t0 = time.monotonic()
    ui = UI(blend, out_dir, env)
    try:
        ui_checks(ui, out_dir, t0)
    finally:
        ui.close()


def ui_checks(ui, out_dir, t0):
    """The UI checks in order; a step returns None or False when the later ones cannot run after it."""
    areas = ui_started(ui, t0)
    if areas is None:
        return
    props, view3d = areas
    button = scroll_to_bake_button(ui, props)
    if button is None:
        return
    first = bake_by_click(ui, props, button)
    if first is None:
        return
    shots, panel_crop = first
    if not inspect_ui_result(ui, out_dir):
        return
    material_preview_shows_maps(ui, view3d)
    if not esc_cancels_second_bake(ui, props, button, panel_crop):
        return
    ui_quits(ui, t0)
    pick_doc_shots(ui, shots)


def ui_started(ui, t0):
    """Wait for bl_ui.py's first report; returns the (Properties, 3D viewport) areas it arranged, or None."""
    s = ui.wait(lambda s: s.get("ready"), 120)
    if not check("UI start", s is not None, f"Blender UI under Xvfb ready after {time.monotonic() - t0:.1f} s "
                 f"({s.get('gpu')})" if s else "the UI did not come up (see ui_blender.log)"):
        return None
    time.sleep(1.0)
    ui.screen_h = s["window"][1]
    props, view3d = s["areas"][s["panel_area"]], s["areas"][s["view_area"]]
    if not check("UI layout", props["type"] == 'PROPERTIES' and view3d["type"] == 'VIEW_3D',
                 f"Properties editor at {ui.x_rect(props)}, 3D viewport at {ui.x_rect(view3d)} (x, y, w, h)"
                 if props["type"] == 'PROPERTIES' else f"areas: {s['areas']}"):
        return None
    return props, view3d


def scroll_to_bake_button(ui, props):
    """Close the splash, scroll the Properties editor to its end (the Photon Bake panel is last in the Render
    tab) and find the Bake button by hover probes; returns its screen position (x, y) or None."""
    rx, ry, rw, rh = props["window_region"]
    # the splash (if any) eats the first event; then 40 wheel-down clicks
    ui.xdo("mousemove", rx + rw // 2, ui.screen_h - (ry + rh // 2), "key", "Escape")
    time.sleep(0.5)
    ui.xdo("click", "--repeat", 40, "--delay", 15, 5)
    time.sleep(1.0)
    x, y, probes = ui.find_button(props["window_region"], "bpy.ops.photon_bake.bake")
    ui.shot("before_bake.png")
    if not check("find Bake button", x is not None,
                 f"Properties > Render > Photon Bake: 'Bake Lightmaps' at screen ({x}, {y}), found by {probes} "
                 f"hover probes (Ctrl+C over a button copies its Python command)" if x is not None
                 else f"no button copied bpy.ops.photon_bake.bake() after {probes} probes"):
        return None
    return x, y


def bake_by_click(ui, props, button):
    """Click Bake, watch the progress bar in panel screenshots until the bake ends; returns (screenshots, the
    panel's crop rectangle) or None."""
    x, y = button
    n_events = len(ui.state().get("events", []))
    ui.xdo("mousemove", x, y, "click", 1)
    s = ui.wait(lambda s: s.get("running") or s.get("has_stats"), 20, 0.05)
    events = (s or {}).get("events", [])[n_events:]
    click = next((e for e in events if e["type"] == 'LEFTMOUSE'), None)
    if not check("click starts the modal bake", s is not None and s.get("running") and click is not None,
                 f"xdotool click at ({x}, {y}) arrived as LEFTMOUSE at window ({click['x']}, {click['y']}); "
                 f"photon_bake_running = True, status '{s.get('status')}'" if s and click and s.get("running")
                 else f"state after click: running={s and s.get('running')} events={events}"):
        return None
    t_click = time.monotonic()
    panel_top = max(0, y - 50)
    panel_crop = (props["x"], panel_top, props["width"], min(ui.screen_h - props["y"] - panel_top, 360))
    shots, workers, s = watch_bake(ui, "progress", panel_crop)
    s = ui.wait(lambda s: not s.get("running"), 300)
    bake_s = time.monotonic() - t_click
    progresses = [round(b, 3) for _p, b, _a, _st in shots]
    moving = len(shots) >= 2 and progresses == sorted(progresses) and progresses[-1] > progresses[0]
    worker_exes = sorted({exe for _pid, exe, _c in workers})
    check("progress bar moves", moving and bool(workers),
          f"{len(shots)} panel screenshots during the bake at progress {progresses}; "
          f"{len(workers)} worker process(es) {worker_exes} with {workers[0][2][1] if workers else '?'}")
    ok = s is not None and s.get("has_stats") and (s.get("status") or "").startswith("Baked 7 lightmap(s)")
    check("UI bake finished", ok,
          f"{bake_s:.1f} s from click to done; status '{s.get('status')}'; {s.get('stat_photons', 0):,.0f} "
          f"photons, {s.get('stat_photons_per_second', 0):,.0f} photons/s, {s.get('stat_workers')} workers"
          if s else "the bake did not finish in time")
    if not ok:
        return None
    time.sleep(0.5)
    ui.shot("panel_after.png", panel_crop)
    return shots, panel_crop


def inspect_ui_result(ui, out_dir):
    """Check that the live scene after the UI bake passes the same inspection as the saved files. False when
    bl_ui.py did not run the inspection: Blender is not answering commands, so the later steps cannot run."""
    if ui.command("inspect") is None:
        return check("UI result inspected in Blender", False, "the inspect command did not run")
    data = load_json(os.path.join(ui.dir, "inspect.json"))
    shutil.copy2(os.path.join(ui.dir, "inspect.json"), os.path.join(out_dir, "ui.json"))
    check_baked("UI result inspected in Blender", data, UI_PHOTONS, os.path.join(ui.dir, "lightmaps"))
    return True


def material_preview_shows_maps(ui, view3d):
    """Switch the viewport to Material Preview and wait until it settles showing the red and green walls."""
    vx, vy, vw, vh = ui.x_rect(view3d)
    view_crop = (vx, vy + 27, vw, vh - 27)  # without the header
    ui.command("material_preview")
    path, secs, settled = settle_viewport(ui, view_crop)
    shutil.copy2(path, os.path.join(ui.shots, "viewport.png"))
    blocked = sum(b for _t, b in ui.state().get("blocked", []))
    full, left, right = wall_colours(path, view_crop[2], view_crop[3])
    errors = ui.state().get("errors")
    return check("viewport in Material Preview", settled and not errors,
                 f"{'settled' if settled else 'not settled'} after {secs:.1f} s (Blender's UI blocked {blocked:.0f} s "
                 f"in all, EEVEE compiling shaders on llvmpipe); mean RGB {[round(v, 3) for v in full]}, left strip "
                 f"{[round(v, 3) for v in left]} (red wall), right strip {[round(v, 3) for v in right]} (green wall)"
                 f"{'; errors ' + str(errors) if errors else ''}")


def esc_cancels_second_bake(ui, props, button, panel_crop):
    """Click Bake again and press Esc (a real key event) once it passed 15 %: the bake stops, no worker is left
    and the scene is exactly as before the click. False when the second bake did not start."""
    before = ui.state()
    x, y = button
    if not (ui.probe(x, y) or "").startswith("bpy.ops.photon_bake.bake"):  # the panel moved: find it again
        x, y, _n = ui.find_button(props["window_region"], "bpy.ops.photon_bake.bake")
    n_events = len(before.get("events", []))
    ui.xdo("mousemove", x, y, "click", 1)
    s = ui.wait(lambda s: s.get("running"), 20, 0.05)
    if not check("second bake started", s is not None, f"click at ({x}, {y})" if s else "not running"):
        return False
    _shots, workers, s = watch_bake(ui, "cancel", panel_crop, until_progress=0.15, max_shots=2)
    at = s.get("progress", 0)
    ui.xdo("key", "Escape")
    t_esc = time.monotonic()
    ui.wait(lambda s: not s.get("running"), 30)
    esc_s = time.monotonic() - t_esc
    time.sleep(0.5)
    s = ui.state()
    ui.shot("panel_cancelled.png", panel_crop)
    esc = [e for e in s.get("events", [])[n_events:] if e["type"] == 'ESC' and e["running"]]
    left_over = ui.children()
    same = s.get("snapshot") == before.get("snapshot") and \
        s.get("stat_seconds_total") == before.get("stat_seconds_total")
    check("Esc cancels, scene unchanged", bool(esc) and "Cancelled" in (s.get("status") or "") and same
          and not left_over,
          f"Esc at progress {at:.2f} ({len(workers)} workers running), bake stopped {esc_s:.1f} s later; "
          f"status '{s.get('status')}'; images, UV maps, material slots and stats identical to before: {same}; "
          f"worker processes left: {len(left_over)}")
    return True


def ui_quits(ui, t0):
    ui.command("quit")
    try:
        rc = ui.proc.wait(30)
    except subprocess.TimeoutExpired:
        rc = None
    return check("UI quit", rc == 0, f"Blender exited {rc}; UI part took {time.monotonic() - t0:.1f} s")


def pick_doc_shots(ui, shots):
    """The README's two pictures: the panel mid-bake (progress closest to 50 %) and the baked viewport."""
    if shots:
        best = min(shots, key=lambda sh: abs(sh[1] - 0.5))
        subprocess.run(["convert", best[0], "-strip", os.path.join(ui.out_dir, "panel.png")], check=True)
    viewport = os.path.join(ui.shots, "viewport.png")
    if os.path.exists(viewport):  # the square camera frame in the middle of the (taller) viewport, 400 px, PNG8
        r = subprocess.run(["identify", "-format", "%w %h", viewport], capture_output=True, text=True, check=True)
        w, h = map(int, r.stdout.split())
        side = min(w, h)
        subprocess.run(["convert", viewport, "-crop", f"{side}x{side}+{(w - side) // 2}+{(h - side) // 2}", "+repage",
                        "-resize", "400x400", "-colors", "256", "-strip", os.path.join(ui.out_dir, "viewport.png")],
                       check=True)


# ------------------------------------------------------------------------------------------------ entry points

def cmd_run(zip_path, out_dir):
    t0 = time.monotonic()
    shutil.rmtree(WORK, ignore_errors=True)
    os.makedirs(WORK)
    os.makedirs(out_dir, exist_ok=True)
    user = os.path.join(WORK, "user")
    env = blender_env(user)
    guarded("install", step_install, zip_path, out_dir, env, user)
    scenes = guarded("scenes", step_scenes, out_dir, env) or ""
    if os.path.isfile(os.path.join(scenes, "cornell.blend")):
        guarded("headless operator", step_operator, scenes, out_dir, env)
        guarded("CLI", step_cli, scenes, out_dir, env)
        guarded("operator vs CLI", step_operator_vs_cli, out_dir)
        guarded("failing cases", step_failures, scenes, out_dir, env)
        guarded("CLI Ctrl-C", step_interrupt, scenes, out_dir, env)
        guarded("staircase", step_staircase, out_dir, env)
        if os.environ.get("DISPLAY"):
            guarded("UI", step_ui, scenes, out_dir, env)
        else:
            check("UI", False, "no DISPLAY (run under chroot.sh run --xvfb)")
    return finish(out_dir, "chroot", time.monotonic() - t0)


def guarded(name, step, *args):
    """Run a step; an exception in the driver itself is a failed check (with the traceback), not the end."""
    try:
        return step(*args)
    except Exception as exc:
        import traceback

        traceback.print_exc()
        check(name, False, f"the driver raised {type(exc).__name__}: {exc}")
        return None


def finish(out_dir, part, seconds):
    path = os.path.join(out_dir, f"results_{part}.json")
    with open(path, "w") as f:
        json.dump({"part": part, "seconds": seconds, "checks": RESULTS}, f, indent=1)
    failed = [r["name"] for r in RESULTS if not r["ok"]]
    print(f"tier.py {part}: {len(RESULTS) - len(failed)} passed, {len(failed)} failed in {seconds:.1f} s"
          + (f" (failed: {', '.join(failed)})" if failed else ""), flush=True)
    return 1 if failed else 0


def load_bake(json_path):
    """An inspected bake (``bl_tier.py inspect``), with the folder of its maps' pixels."""
    data = load_json(json_path)
    data["maps_dir"] = maps_dir(json_path)
    return data


def map_pixels(data, ob, kind: str = ""):
    """The RGB pixels of ``ob``'s map (``kind`` ".raw": of its raw bake), as ``bl_tier.inspect`` wrote them
    (float32, little-endian); None if absent."""
    path = os.path.join(data["maps_dir"], f"{ob}{kind}.f32")
    if not os.path.isfile(path):
        return None
    values = array.array("f")
    with open(path, "rb") as f:
        values.frombytes(f.read())
    if sys.byteorder != "little":
        values.byteswap()
    return values


def same_maps(name: str, a: dict, b: dict, what: str) -> bool:
    """Check that two inspected bakes hold the same 7 maps: their raw bakes texel by texel within MAP_ROUNDING and
    the maps shown within POST_ROUNDING (see the comments at the top), and say how many texel values are
    bit-identical and how far apart the others are, in units of U."""
    problems, figures = [], []
    for kind, bound, label in ((".raw", MAP_ROUNDING, "raw bakes"), ("", POST_ROUNDING, "maps")):
        texels, identical, worst = 0, 0, 0.0
        for ob in BAKED:
            pa, pb = map_pixels(a, ob, kind), map_pixels(b, ob, kind)
            if pa is None or pb is None or len(pa) != len(pb):
                problems.append(f"{ob}: {label[:-1]} pixels missing or of another size")
                continue
            texels += len(pa)
            identical += sum(u == v for u, v in zip(pa, pb))
            apart = max((abs(u - v) / max(abs(u), abs(v)) for u, v in zip(pa, pb) if u != v), default=0.0)
            worst = max(worst, apart)
            if apart > bound:
                sa, sb = (d["objects"][ob].get("surface_mean_rgb") or [0.0] * 3 for d in (a, b))
                mean_apart = max(abs(u / v - 1) if v > 0 else float("inf") for u, v in zip(sa, sb))
                problems.append(f"{ob}: {label} texels up to {apart:.2e} apart, relative (bound {bound:.2e}; "
                                f"surface mean {mean_apart:.2e})")
        figures.append(f"{label}: {identical:,} of {texels:,} texel values bit-identical, the rest at most "
                       f"{worst / UNIT_ROUNDOFF:.1f} U apart, relative (bound {bound / UNIT_ROUNDOFF:.0f} U)")
    workers = f"{a.get('stat_workers', 0):.0f} and {b.get('stat_workers', 0):.0f} workers"
    if problems:
        return check(name, False, f"{what}: {'; '.join(problems)}; {workers}")
    fl = a["objects"]["floor"]["surface_mean_rgb"]
    return check(name, True, f"{what}: all 7 maps the same; {'; '.join(figures)}; U = 2^-24; "
                 f"{a.get('stat_photons', 0):,.0f} photons, {workers}; floor surface mean E/pi = "
                 f"({fl[0]:.4f}, {fl[1]:.4f}, {fl[2]:.4f})")


def step_operator_vs_cli(out_dir):
    """The operator and the CLI bake the same file in the same Blender: their maps must be the same."""
    paths = [os.path.join(out_dir, f"{n}.json") for n in ("operator", "cli")]
    missing = [p for p in paths if not os.path.isfile(p)]
    if missing:
        return check("operator vs CLI", False, f"{', '.join(missing)} missing")
    return same_maps("operator vs CLI", *map(load_bake, paths), "operator and CLI bakes of one file")


def cmd_compare(out_dir, ref_json):
    """Real Blender's operator and CLI bakes against the bpy-module bake of the same file."""
    ref = load_bake(ref_json)
    for name in ("operator", "cli"):
        path = os.path.join(out_dir, f"{name}.json")
        if not os.path.isfile(path):
            check(f"{name} vs bpy module", False, f"{path} missing")
            continue
        got = load_bake(path)
        same_maps(f"{name} vs bpy module", got, ref,
                       f"Blender {got.get('blender')} and the bpy module {ref.get('blender')}")
    return finish(out_dir, "compare", 0.0)


def main(argv):
    if len(argv) == 3 and argv[0] == "run":
        return cmd_run(argv[1], argv[2])
    if len(argv) == 3 and argv[0] == "compare":
        return cmd_compare(argv[1], argv[2])
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
