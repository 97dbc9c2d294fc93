"""Blender-side half of the UI check of the real-Blender tier (tests/real_blender/tier.py drives it from outside).

Run as ``blender FILE --python tests/real_blender/bl_ui.py -- DIR``. It only arranges the UI and reports; every click
and key press comes from outside as real X input events (xdotool).

- Layout: the 3D viewport of the Layout workspace is split; its left part becomes a Properties editor on the
  Render tab (where the Photon Bake panel lives), the right part stays a 3D viewport looking through the camera.
- ``DIR/state.json`` is rewritten every 0.1 s: the bake's progress as the panel shows it
  (``WindowManager.photon_bake_*``), the statistics, the baked images, a snapshot of everything a bake changes,
  the areas (window coordinates, origin bottom-left), the mouse presses and key presses seen (from a modal
  logger), and "probes": after each Ctrl+C, what it put on the clipboard (over an operator button Blender copies
  its Python command, e.g. ``bpy.ops.photon_bake.bake()``) and where the mouse was.
- ``DIR/commands.txt``: one command per line, run once each: ``material_preview`` (viewport to Material Preview
  through the camera, exposure from the lightmaps), ``inspect`` (``bl_tier.inspect()`` → ``DIR/inspect.json``),
  ``quit``.
"""

import json
import os
import sys
import time

import bpy

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bl_tier  # noqa: E402

ARGS = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
DIR = ARGS[0] if ARGS else "/tmp/tier_ui"
STATE = {"ready": False, "events": [], "probes": [], "commands_done": [], "errors": []}
T0 = time.monotonic()


def _log(*args):
    print("UI", *args, flush=True)


class TIER_OT_log_events(bpy.types.Operator):
    bl_idname = "wm.photon_bake_tier_log_events"
    bl_label = "Log input events (real-Blender tier)"

    def invoke(self, context, event):
        context.window_manager.modal_handler_add(self)
        return {'RUNNING_MODAL'}

    def modal(self, context, event):
        if event.value == 'PRESS' and event.type in {'LEFTMOUSE', 'ESC'}:
            e = {"type": event.type, "x": event.mouse_x, "y": event.mouse_y, "t": round(time.monotonic() - T0, 2),
                 "running": bool(context.window_manager.photon_bake_running)}
            STATE["events"].append(e)
            _log("EVENT", e)
        if event.value == 'PRESS' and event.type == 'C' and event.ctrl:
            xy = (event.mouse_x, event.mouse_y)
            bpy.app.timers.register(lambda: _read_probe(xy), first_interval=0.05)
        return {'PASS_THROUGH'}


def _read_probe(xy):
    wm = bpy.context.window_manager
    STATE["probes"].append({"x": xy[0], "y": xy[1], "clipboard": wm.clipboard[:200]})
    wm.clipboard = ""
    return None


def _window():
    return bpy.context.window_manager.windows[0]


def _areas():
    out = []
    for a in _window().screen.areas:
        win = next((r for r in a.regions if r.type == 'WINDOW'), None)
        out.append({"type": a.type, "x": a.x, "y": a.y, "width": a.width, "height": a.height,
                    "window_region": [win.x, win.y, win.width, win.height] if win else None})
    return out


def _setup():
    """Split the 3D viewport: Properties (Render tab) on the left, the viewport on the right."""
    w = _window()
    v3d = next(a for a in w.screen.areas if a.type == 'VIEW_3D')
    region = next(r for r in v3d.regions if r.type == 'WINDOW')
    with bpy.context.temp_override(window=w, screen=w.screen, area=v3d, region=region):
        bpy.ops.screen.area_split(direction='VERTICAL', factor=0.45)
    left = min((a for a in w.screen.areas if a.type == 'VIEW_3D'), key=lambda a: a.x)
    left.type = 'PROPERTIES'
    STATE["panel_area"] = list(w.screen.areas).index(left)
    STATE["view_area"] = list(w.screen.areas).index(max((a for a in w.screen.areas if a.type == 'VIEW_3D'),
                                                        key=lambda a: a.x))
    with bpy.context.temp_override(window=w):
        bpy.ops.wm.photon_bake_tier_log_events('INVOKE_DEFAULT')
    bpy.app.timers.register(_setup_2, first_interval=0.5)  # a new editor's tabs exist after it drew once
    return None


def _setup_2():
    w = _window()
    for i, a in enumerate(w.screen.areas):
        if i == STATE["panel_area"]:
            a.spaces.active.context = 'RENDER'
        if i == STATE["view_area"]:
            a.spaces.active.region_3d.view_perspective = 'CAMERA'
            a.spaces.active.overlay.show_overlays = False
            a.spaces.active.show_gizmo = False
            a.spaces.active.show_region_toolbar = False
            a.spaces.active.show_region_tool_header = False
            region = next(r for r in a.regions if r.type == 'WINDOW')
            with bpy.context.temp_override(window=w, screen=w.screen, area=a, region=region):
                bpy.ops.view3d.view_center_camera()
    # The maps are emission-only materials, so EEVEE's shadows change nothing in Material Preview; without them
    # llvmpipe compiles its shaders in about half the time (the UI is blocked while it does).
    if hasattr(bpy.context.scene.eevee, "use_shadows"):
        bpy.context.scene.eevee.use_shadows = False
    import gpu

    STATE["gpu"] = f"{gpu.platform.backend_type_get()} | {gpu.platform.renderer_get()}"
    STATE["window"] = [w.width, w.height]
    STATE["ready"] = True
    _log("READY", STATE["window"], STATE["gpu"])
    return None


def _material_preview():
    """Material Preview through the camera, with an exposure that puts the brighter lightmap texels near 0.8."""
    import math

    import numpy as np

    brightest = [np.quantile(bl_tier._pixels(ob.photon_bake.image)[..., :3].max(axis=-1), 0.9)
                 for ob in bpy.context.scene.objects if ob.type == 'MESH' and ob.photon_bake.image is not None]
    if brightest and max(brightest) > 0:
        bpy.context.scene.view_settings.exposure = math.log2(0.8 / float(max(brightest)))
    for a in _window().screen.areas:
        if a.type == 'VIEW_3D':
            a.spaces.active.shading.type = 'MATERIAL'
            a.spaces.active.shading.use_scene_world = True  # the scene has no world: black around the box
            a.tag_redraw()


def _run_commands():
    path = os.path.join(DIR, "commands.txt")
    if not os.path.exists(path):
        return
    with open(path) as f:
        lines = [line.strip() for line in f if line.strip()]
    for i, cmd in enumerate(lines):
        if i < len(STATE["commands_done"]):
            continue
        STATE["commands_done"].append(cmd)
        _log("COMMAND", cmd)
        try:
            if cmd == "material_preview":
                _material_preview()
            elif cmd == "inspect":
                with open(os.path.join(DIR, "inspect.json.tmp"), "w") as f:
                    json.dump(bl_tier.inspect(), f, indent=1, sort_keys=True)
                os.replace(os.path.join(DIR, "inspect.json.tmp"), os.path.join(DIR, "inspect.json"))
            elif cmd == "quit":
                _write_state()
                bpy.ops.wm.quit_blender()
            else:
                raise ValueError(f"unknown command {cmd!r}")
        except Exception as exc:  # reported to the driver, which fails the check
            STATE["errors"].append(f"{cmd}: {type(exc).__name__}: {exc}")
            _log("ERROR", STATE["errors"][-1])


def _write_state():
    wm = bpy.context.window_manager
    s = bpy.context.scene.photon_bake
    STATE.update({
        "t": round(time.monotonic() - T0, 2), "running": bool(wm.photon_bake_running),
        "progress": float(wm.photon_bake_progress), "status": wm.photon_bake_status,
        "has_stats": bool(s.has_stats), "last_message": s.last_message,
        "stat_photons": float(s.stat_photons), "stat_photons_per_second": float(s.stat_photons_per_second),
        "stat_seconds_total": float(s.stat_seconds_total), "stat_workers": int(s.stat_workers),
        "snapshot": bl_tier.snapshot(), "areas": _areas(), "pid": os.getpid(),
    })
    tmp = os.path.join(DIR, "state.json.tmp")
    with open(tmp, "w") as f:
        json.dump(STATE, f, indent=1, sort_keys=True)
    os.replace(tmp, os.path.join(DIR, "state.json"))


def _tick():
    now = time.monotonic()
    last = STATE.get("_last_tick")
    if last is not None and now - last > 1.0:  # the main loop was blocked (shader compilation on llvmpipe)
        STATE.setdefault("blocked", []).append([round(last - T0, 1), round(now - last, 1)])
    STATE["_last_tick"] = now
    try:
        _run_commands()
        _write_state()
    except Exception as exc:
        STATE["errors"].append(f"tick: {type(exc).__name__}: {exc}")
        _log("ERROR", STATE["errors"][-1])
    return 0.1


def main():
    os.makedirs(DIR, exist_ok=True)
    bpy.utils.register_class(TIER_OT_log_events)
    bpy.app.timers.register(_setup, first_interval=0.5)
    bpy.app.timers.register(_tick, first_interval=1.0)


main()
