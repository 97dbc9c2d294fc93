"""``blender --command photon_bake FILE.blend [options]``: bake a .blend file from the command line.

Registered with ``bpy.utils.register_cli_command`` (the add-on must be enabled in the user preferences, since
``--command`` runs after extensions load). Progress goes to stdout; exit code 0 on success, 1 when the bake fails
(message on stderr), 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import os
import sys

COMMAND = "photon_bake"


def _at_least_one(text: str) -> int:
    """An argparse type: an integer ≥ 1 (Blender would clamp a smaller one silently)."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, not {value}")
    return value


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"blender --command {COMMAND}",
        description="Bake photon-traced lightmaps into a .blend file (settings not given here come from the "
                    "file's Scene ▸ Photon Bake settings).",
    )
    p.add_argument("blend", help="the .blend file to open and bake")
    p.add_argument("--photons", type=int, help="total photons (default: the file's setting)")
    p.add_argument("--seed", type=int, help="random seed")
    p.add_argument("--method", choices=("PHYSICAL", "PAPER"), type=str.upper, help="normalisation method")
    p.add_argument("--gather", choices=("FULL", "DIRECT", "NONE"), type=str.upper,
                   help="what each texel gathers (PHYSICAL only): direct light and a final gather, direct light "
                        "only, or nothing (the pure photon histogram)")
    p.add_argument("--direct-samples", type=_at_least_one, metavar="N",
                   help="light samples per texel and their shadow rays (four from each surface point where "
                        "every light has extent, else one)")
    p.add_argument("--gather-samples", type=_at_least_one, metavar="N",
                   help="final-gather rays per texel, eight from each surface point")
    p.add_argument("--denoiser", choices=("NLM", "OIDN", "NONE"), type=str.upper,
                   help="how the maps are denoised: the built-in NLM filter, Open Image Denoise (needs the pyoidn "
                        "module) or not at all")
    p.add_argument("--denoise-strength", type=float, metavar="S", help="scales the denoiser's filter (0: off)")
    p.add_argument("--no-stitch", action="store_true", help="do not stitch the lightmaps' UV seams")
    p.add_argument("--lit-side", choices=("AUTO", "FRONT"), type=str.upper,
                   help="AUTO: bake the side of each face the light reaches; FRONT: the side its normal points to")
    p.add_argument("--refine", action="store_true",
                   help="re-run only the post-passes (denoise, dilate, stitch) on the file's last bake, with the "
                        "settings given here, tracing nothing")
    p.add_argument("--output", metavar="DIR",
                   help="folder for the OpenEXR lightmaps (relative to the current folder; '//' = the .blend's)")
    p.add_argument("--workers", type=int, help="worker processes (0 = all cores)")
    p.add_argument("--scheduler", metavar="ADDR",
                   help="bake on a Dask cluster: local:N (N workers started on this computer) or a running "
                        "scheduler's address, tcp://host:port or tls://host:port (empty: this computer's workers)")
    p.add_argument("--texels-per-unit", type=float, help="texels per metre for objects with resolution 0")
    p.add_argument("--max-resolution", type=int, help="largest derived lightmap size")
    p.add_argument("--unwrap", choices=("XATLAS", "EXISTING"), type=str.upper, help="lightmap UV source")
    p.add_argument("--save", action="store_true", help="save the .blend file after the bake")
    return p


def _fail(message: str, code: int = 1) -> int:
    print(f"photon_bake: error: {message}", file=sys.stderr, flush=True)
    return code


def main(argv) -> int:
    """Run the command; returns the exit code (never raises SystemExit)."""
    try:
        args = parser().parse_args(list(argv))
    except SystemExit as exc:  # --help (0) or a usage error (2, message already on stderr)
        return int(exc.code or 0)

    import bpy

    from . import operators

    path = os.path.abspath(args.blend)
    if not os.path.isfile(path):
        return _fail(f"no such .blend file: {args.blend}")
    try:
        bpy.ops.wm.open_mainfile(filepath=path)
    except RuntimeError as exc:
        return _fail(f"cannot open {args.blend}: {exc}")
    s = bpy.context.scene.photon_bake
    for name in ("photons", "seed", "method", "gather", "direct_samples", "gather_samples", "denoiser",
                 "denoise_strength", "lit_side", "workers", "scheduler", "texels_per_unit", "max_resolution",
                 "unwrap"):
        value = getattr(args, name)
        if value is not None:
            try:
                setattr(s, name, value)
            except (TypeError, ValueError) as exc:
                return _fail(f"--{name.replace('_', '-')}: {exc}", 2)
    if args.no_stitch:
        s.stitch_seams = False
    if args.output is not None:
        s.output_dir = args.output if args.output.startswith("//") else os.path.abspath(args.output) + os.sep
    print(f"Photon Bake: {'refining' if args.refine else 'baking'} {path}", flush=True)
    from ..engine.interrupts import BakeInterrupted

    BakeCancelled, user_errors = operators.error_types()
    run = operators.run_refine if args.refine else operators.run_bake
    try:
        msg, warnings = run(bpy.context, progress=operators.StdoutProgress())
    except BakeInterrupted as exc:  # SIGINT or SIGTERM: workers stopped, job folder gone, nothing written
        operators.say_interrupted(exc, "Refine" if args.refine else "Bake")
        return exc.exit_code
    except BakeCancelled:
        return _fail("bake cancelled")
    except user_errors as exc:
        return _fail(str(exc))
    except Exception as exc:  # an engine bug: traceback on stderr, non-zero exit
        import traceback

        traceback.print_exc()
        return _fail(f"unexpected {type(exc).__name__}: {exc}")
    for w in warnings:
        print(f"Photon Bake: warning: {w}", flush=True)
    print(f"Photon Bake: {msg}", flush=True)
    if args.save:
        try:
            bpy.ops.wm.save_mainfile()
        except RuntimeError as exc:
            return _fail(f"cannot save {path}: {exc}")
        print(f"Photon Bake: saved {path}", flush=True)
    return 0


_handle = None


def register():
    global _handle
    import bpy

    from . import compat

    if compat.has_cli_commands(bpy) and _handle is None:
        _handle = bpy.utils.register_cli_command(COMMAND, main)


def unregister():
    global _handle
    import bpy

    if _handle is not None:
        bpy.utils.unregister_cli_command(_handle)
        _handle = None
