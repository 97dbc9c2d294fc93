"""Operators: ``photon_bake.bake`` (modal from the UI, synchronous from scripts and in background mode),
``photon_bake.refine`` (the post-passes again on the last bake, in seconds), ``photon_bake.cancel`` and
``photon_bake.clear``.

``run_bake`` is the whole synchronous pipeline (extract → engine bake → assign → stats) and is what scripts, the
CLI and tests call through the operator. The modal path starts the same engine bake as a ``BakeJob`` and polls it
from a window-manager timer; the scene is only written after the job succeeded, so Esc / Cancel / errors leave it
exactly as it was.
"""

from __future__ import annotations

import sys
import time
import traceback

import bpy

from .assign import assign
from .assign.clear import clear
from .assign.stats import store_post_stats, store_stats
from .extract import extract
from .records import AssignError, ExtractError

_state = {"cancel_requested": False, "running": None}


class StdoutProgress:
    """Prints progress lines to stdout, at most one per percent or message change."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stdout
        self.last = None

    def __call__(self, fraction: float, message: str):
        key = (int(fraction * 100), message.split(":")[0])
        if key != self.last:
            self.last = key
            print(f"Photon Bake: {fraction * 100:5.1f}%  {message}", file=self.stream, flush=True)


def finish(context, extracted, result, started: float):
    """Assign a successful result to the scene and fill the statistics. Returns (message, the bake's and the
    assign stage's warnings)."""
    t0 = time.perf_counter()
    warnings = [*result.warnings, *assign(context, extracted, result)]
    store_stats(context.scene, result.stats, time.perf_counter() - t0, len(extracted.targets))
    total = time.perf_counter() - started
    msg = f"Baked {len(extracted.targets)} lightmap(s), {result.stats.photons:,} photons in {total:.1f} s"
    context.scene.photon_bake.last_message = msg
    return msg, warnings


def _interruptible(cancel):
    """In background mode (scripts, the CLI, a farm) SIGINT and SIGTERM stop the bake (``interruptible``): a
    context that yields the bake's cancel check, ``cancel`` or a signal. In the UI, Esc cancels and the signals
    keep Blender's own handling."""
    import contextlib

    from ..engine.interrupts import interruptible

    @contextlib.contextmanager
    def either():
        with interruptible() as interrupted:
            yield lambda: interrupted() or (cancel is not None and cancel())

    return either() if bpy.app.background else contextlib.nullcontext(cancel)


def run_bake(context, progress=None, cancel=None):
    """Synchronous bake of the current scene. Returns (message, warnings). Raises ``ExtractError``,
    ``AssignError`` or ``BakeError`` with a clear message, ``BakeCancelled`` when ``cancel()`` turned True (its
    ``BakeInterrupted`` when a signal stopped a background bake); the scene is then unchanged."""
    from ..engine.bake import bake

    started = time.perf_counter()
    extracted = extract(context)
    with _interruptible(cancel) as stop:
        result = bake(extracted.scene, extracted.settings, progress=progress, cancel=stop)
    msg, warnings = finish(context, extracted, result, started)
    return msg, [*extracted.warnings, *warnings]


def run_refine(context, progress=None, cancel=None):
    """Re-run the post-passes (denoise → dilate → stitch) on every baked object's raw bake with the scene's
    current settings, tracing nothing. Returns (message, warnings); raises as ``run_bake``."""
    from ..engine.bake import refine
    from .assign.refine import raw_files, refinable_objects, write_refined
    from .properties import bake_settings

    started = time.perf_counter()
    objects = refinable_objects(context.scene)
    if not objects:
        raise AssignError("There is no bake to refine: bake first (Refine re-runs the denoiser and the seam "
                          "stitching on the last bake without tracing again)")
    s = context.scene.photon_bake
    with _interruptible(cancel) as stop:
        settings = bake_settings(s)
        result = refine(raw_files(objects), settings.post, settings.workers, progress, stop, settings.scheduler)
    write_refined(objects, result.lightmaps)
    store_post_stats(context.scene, result.stats)
    msg = f"Refined {len(objects)} lightmap(s) in {time.perf_counter() - started:.1f} s"
    s.last_message = msg
    return msg, list(result.warnings)


def error_types():
    """(the cancel exception, the errors whose message is for the user)."""
    from ..engine.errors import BakeCancelled, BakeError

    return BakeCancelled, (ExtractError, AssignError, BakeError)


def say_interrupted(exc, what: str) -> None:
    """The one line a signal's stop prints (stderr): what was interrupted, by which signal, and that nothing was
    changed."""
    print(f"Photon Bake: {what.lower()} {exc}", file=sys.stderr, flush=True)


def run_reporting(op, context, run, what: str) -> set:
    """Run ``run_bake`` or ``run_refine`` synchronously for the operator ``op``, its outcome reported to the user
    (and printed): the operator's return value."""
    from ..engine.interrupts import BakeInterrupted

    BakeCancelled, user_errors = error_types()
    try:
        msg, warnings = run(context, progress=StdoutProgress())
    except BakeInterrupted as exc:  # the process ends as the signal would have ended it, the bake undone
        say_interrupted(exc, what)
        exc.resignal()
        return {'CANCELLED'}
    except BakeCancelled:
        op.report({'WARNING'}, f"{what} cancelled; nothing was changed")
        return {'CANCELLED'}
    except user_errors as exc:
        op.report({'ERROR'}, str(exc))
        return {'CANCELLED'}
    except Exception as exc:  # an engine bug: say so, with the traceback on stderr, scene unchanged
        traceback.print_exc()
        op.report({'ERROR'}, f"Photon Bake failed unexpectedly ({type(exc).__name__}: {exc})")
        return {'CANCELLED'}
    for w in warnings:
        op.report({'WARNING'}, w)
        print(f"Photon Bake: warning: {w}", flush=True)
    op.report({'INFO'}, msg)
    print(f"Photon Bake: {msg}", flush=True)
    return {'FINISHED'}


def _redraw(context):
    wm = context.window_manager
    for window in wm.windows:
        for area in window.screen.areas:
            if area.type in ('PROPERTIES', 'VIEW_3D', 'STATUSBAR'):
                area.tag_redraw()


class PHOTONBAKE_OT_bake(bpy.types.Operator):
    """Bake photon-traced lightmaps for the scene's meshes (Esc cancels)"""

    bl_idname = "photon_bake.bake"
    bl_label = "Bake Lightmaps"
    bl_options = {'REGISTER', 'UNDO'}  # one undo step for the whole bake (the .exr files stay on disk)

    _job = None
    _timer = None
    _extracted = None
    _started = 0.0

    @classmethod
    def poll(cls, context):
        if _state["running"] is not None:  # the button greys out with this tip; a script gets it as its error
            cls.poll_message_set("A bake is already running: wait for it to finish or cancel it (Esc or "
                                 "Cancel Bake) before starting another")
            return False
        return context.scene is not None

    def _report_warnings(self, warnings):
        for w in warnings:
            self.report({'WARNING'}, w)
            print(f"Photon Bake: warning: {w}", flush=True)

    def execute(self, context):
        return run_reporting(self, context, run_bake, "Bake")

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        from ..engine.bake import BakeJob

        try:
            self._extracted = extract(context)
            self._job = BakeJob(self._extracted.scene, self._extracted.settings)
        except error_types()[1] as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        self._report_warnings(self._extracted.warnings)
        self._started = time.perf_counter()
        _state["cancel_requested"] = False
        _state["running"] = self._job
        wm = context.window_manager
        wm.photon_bake_progress = 0.0
        wm.photon_bake_status = "Starting"
        wm.photon_bake_running = True
        self._job.start()
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.modal_handler_add(self)
        return {'RUNNING_MODAL'}

    def _end(self, context):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.photon_bake_running = False
        _state["running"] = None
        _state["cancel_requested"] = False
        _redraw(context)

    def modal(self, context, event):
        job = self._job
        if event.type == 'ESC' or _state["cancel_requested"]:
            job.cancel()
            context.window_manager.photon_bake_status = "Cancelling"
        if event.type != 'TIMER' and not job.done:
            return {'PASS_THROUGH'}
        wm = context.window_manager
        wm.photon_bake_progress = float(job.fraction)
        wm.photon_bake_status = str(job.message)
        _redraw(context)
        if not job.done:
            return {'PASS_THROUGH'}
        BakeCancelled, user_errors = error_types()
        try:
            result = job.result()
            msg, warnings = finish(context, self._extracted, result, self._started)
        except BakeCancelled:
            wm.photon_bake_status = "Cancelled; nothing was changed"
            self.report({'WARNING'}, "Bake cancelled; nothing was changed")
            self._end(context)
            return {'CANCELLED'}
        except Exception as exc:
            if not isinstance(exc, user_errors):
                traceback.print_exc()
            wm.photon_bake_status = f"Failed: {exc}"
            self.report({'ERROR'}, str(exc))
            self._end(context)
            return {'CANCELLED'}
        wm.photon_bake_status = msg
        wm.photon_bake_progress = 1.0
        self._report_warnings(warnings)
        self.report({'INFO'}, msg)
        self._end(context)
        return {'FINISHED'}

    def cancel(self, context):  # Blender calls this when the modal operator is aborted (file load, quit)
        if self._job is not None:
            self._job.cancel()
            try:
                self._job.result(timeout=10)
            except BaseException:
                pass
        self._end(context)


class PHOTONBAKE_OT_refine(bpy.types.Operator):
    """Re-run the denoiser, dilation and seam stitching on the last bake with the current settings, without
    tracing again (seconds)"""

    bl_idname = "photon_bake.refine"
    bl_label = "Refine Lightmaps"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return _state["running"] is None and context.scene is not None

    def execute(self, context):
        return run_reporting(self, context, run_refine, "Refine")


class PHOTONBAKE_OT_cancel(bpy.types.Operator):
    """Stop the running bake; the scene stays as it was"""

    bl_idname = "photon_bake.cancel"
    bl_label = "Cancel Bake"

    @classmethod
    def poll(cls, context):
        return _state["running"] is not None

    def execute(self, context):
        _state["cancel_requested"] = True
        job = _state["running"]
        if job is not None:
            job.cancel()
        return {'FINISHED'}


class PHOTONBAKE_OT_clear(bpy.types.Operator):
    """Remove the lightmaps, the lightmap UV maps and material copies the bake added, restoring the materials"""

    bl_idname = "photon_bake.clear"
    bl_label = "Clear Lightmaps"
    bl_options = {'REGISTER', 'UNDO'}

    selected_only: bpy.props.BoolProperty(name="Selected Only", default=False,
                                          description="Clear only the selected objects")

    @classmethod
    def poll(cls, context):
        return _state["running"] is None

    def execute(self, context):
        objects = context.selected_objects if self.selected_only else None
        n = clear(objects)
        if n == 0 or objects is None:
            context.scene.photon_bake.has_stats = False if objects is None else context.scene.photon_bake.has_stats
        self.report({'INFO'}, f"Cleared {n} lightmap(s)")
        return {'FINISHED'}


classes = (PHOTONBAKE_OT_bake, PHOTONBAKE_OT_refine, PHOTONBAKE_OT_cancel, PHOTONBAKE_OT_clear)


def shutdown():
    """Stop a running job (unregister / exit)."""
    job = _state.get("running")
    if job is not None:
        job.cancel()
        try:
            job.result(timeout=10)
        except BaseException:
            pass
    _state["running"] = None
