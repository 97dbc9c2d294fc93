"""Blender-side half of tests/real_blender/smoke.sh: prove that the UI runs under Xvfb and gets real input events.

Run as `blender --factory-startup --python tests/real_blender/smoke_ui.py -- SECONDS`. Prints (flushed, one per line):
  GPU <backend> | <renderer> | <version>     the drawing backend
  READY <window width> <window height>      once a modal event logger runs in the first window
  EVENT <type> <mouse_x> <mouse_y>          each mouse button press (window coordinates, origin bottom-left)
  SELECTED <names>                          the selected objects, whenever that changes
then quits SECONDS (default 20) after READY.
"""
import sys

import bpy


class SMOKE_OT_log_events(bpy.types.Operator):
    bl_idname = "wm.photon_bake_smoke_log_events"
    bl_label = "Log input events (smoke test)"

    def invoke(self, context, event):
        context.window_manager.modal_handler_add(self)
        return {'RUNNING_MODAL'}

    def modal(self, context, event):
        if event.type in {'LEFTMOUSE', 'RIGHTMOUSE', 'MIDDLEMOUSE'} and event.value == 'PRESS':
            print("EVENT", event.type, event.mouse_x, event.mouse_y, flush=True)
        return {'PASS_THROUGH'}


_ARGS = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
SECONDS = float(_ARGS[0]) if _ARGS else 20.0
_last_selection = None


def _start():
    window = bpy.context.window_manager.windows[0]
    with bpy.context.temp_override(window=window):
        bpy.ops.wm.photon_bake_smoke_log_events('INVOKE_DEFAULT')
    import gpu
    print("GPU", gpu.platform.backend_type_get(), "|", gpu.platform.renderer_get(), "|",
          gpu.platform.version_get(), flush=True)
    print("READY", window.width, window.height, flush=True)
    bpy.app.timers.register(_quit, first_interval=SECONDS)  # counted from READY: a loaded machine starts slowly
    return None


def _watch_selection():
    global _last_selection
    names = sorted(ob.name for ob in bpy.context.scene.objects if ob.select_get())
    if names != _last_selection:
        _last_selection = names
        print("SELECTED", " ".join(names) or "-", flush=True)
    return 0.25


def _quit():
    print("QUIT", flush=True)
    bpy.ops.wm.quit_blender()
    return None


def main():
    bpy.utils.register_class(SMOKE_OT_log_events)
    bpy.app.timers.register(_start, first_interval=0.5)
    bpy.app.timers.register(_watch_selection, first_interval=0.5)


main()
