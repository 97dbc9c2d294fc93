"""The Japanese classroom's default bake against a photon_bake reference with ``--scale`` (16) times its samples,
in the ``bpy`` module: the per-texel error that a user's default bake has left once it is denoised.

The classroom GLB is imported with Blender's glTF importer as ``cycles_classroom.py`` imports it (its ground quad
cut down, a constant sky) and read by ``extract`` at the panel's defaults. The engine then bakes it twice at the
defaults (seeds 1 and 2) and twice with the photons, the direct samples and the gather samples each times
``--scale`` and no post-passes (seeds 11 and 12: a reference holds no filter's bias). The reference bakes are
cached under ``out/bench_cache`` by their settings and the engine's source (``bench.engine_fingerprint``, which
leaves the post-passes out: they do not touch a raw map), so a change to the denoiser re-runs only the defaults.
The default bakes are the same unwrap as the reference (xatlas is deterministic); the script checks that every
map has the same size and covered texels.

Figures, over the texels valid (baked, not filled) in all four bakes: the relative RMSE per texel (RMS over texels
and RGB over the mean) of the default bake, raw and denoised, against the mean of the two reference bakes. That
mean has noise of its own, estimated from the two seeds' difference ((R1 − R2)²/4 per texel is the variance of
their mean) and taken out in quadrature: err² = mean((B − R̄)²) − mean((R1 − R2)²)/4. Both figures are printed.
The last line printed is JSON. Usage: ``.venv/bin/python benchmarks/classroom_reference.py [--scenes DIR]
[--scale 16]`` (about 30 min on the 2-core VM the first time, 3 min with the reference cached).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pathlib
import sys
import tempfile
import time
from dataclasses import replace

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

TARGET_RMSE = 0.025
TARGET_POST_SHARE = 0.10
"""The issue's targets: the denoised default bake within 2.5 % per texel of the reference, its denoise and stitch
passes at most a tenth of the bake's time."""
DEFAULT_SEEDS = (1, 2)
REFERENCE_SEEDS = (11, 12)


def maps_of(result, final: bool) -> dict:
    """{object: (values (H, W, 3) float64, valid (H, W))}: the finished maps (``final``) or the raw ones (direct +
    indirect, before any post-pass) of an engine ``BakeResult``."""
    out = {}
    for lm, raw in zip(result.lightmaps, result.raw):
        values = lm.pixels if final else (raw.indirect if raw.direct is None else raw.direct + raw.indirect)
        out[lm.name] = (np.asarray(values, np.float64), np.asarray(raw.valid) & np.asarray(raw.covered))
    return out


def stacked(maps: dict, names: list, where: dict) -> np.ndarray:
    """(n, 3) the values of ``maps`` at the texels ``where`` of every object in ``names``, in order."""
    return np.concatenate([maps[n][0][where[n]] for n in names])


def reference_bakes(scene, settings, scale: int) -> tuple[list, list, str]:
    """The two reference bakes' raw maps ({object: (values, valid)}), their seconds, and the cache file."""
    from bench import CACHE, engine_fingerprint, timed_bake

    reference = replace(settings, photons=settings.photons * scale, direct_samples=settings.direct_samples * scale,
                        gather_samples=settings.gather_samples * scale, denoiser="NONE", stitch_seams=False)
    key = hashlib.sha256(f"{reference!r} {REFERENCE_SEEDS} {engine_fingerprint()}".encode()).hexdigest()[:16]
    path = CACHE / f"classroom_reference_{key}.npz"
    if path.exists():
        with np.load(path, allow_pickle=False) as data:
            names = [str(n) for n in data["names"]]
            bakes = [{n: (data[f"values{k}_{i}"], data[f"valid{k}_{i}"]) for i, n in enumerate(names)}
                     for k in range(len(REFERENCE_SEEDS))]
            print(f"  reference  cached in {path.relative_to(REPO)}", flush=True)
            return bakes, [float(s) for s in data["seconds"]], str(path)
    bakes, seconds = [], []
    for seed in REFERENCE_SEEDS:
        print(f"  reference  seed {seed}: {reference.photons:,} photons, {reference.direct_samples} direct / "
              f"{reference.gather_samples} gather samples per texel, no post-passes", flush=True)
        result, wall, _ = timed_bake(scene, replace(reference, seed=seed))
        bakes.append(maps_of(result, final=False))
        seconds.append(wall)
        print(f"             {wall:.1f} s", flush=True)
        del result
    names = list(bakes[0])
    arrays = {f"{kind}{k}_{i}": bake[n][j] for k, bake in enumerate(bakes) for i, n in enumerate(names)
              for j, kind in enumerate(("values", "valid"))}
    CACHE.mkdir(parents=True, exist_ok=True)
    np.savez(path, names=np.array(names), seconds=np.array(seconds), settings=repr(reference), **arrays)
    return bakes, seconds, str(path)


def relative_rmse(values: np.ndarray, reference: np.ndarray, reference_variance: np.ndarray) -> tuple[float, float]:
    """(as measured, with the reference's own noise taken out) relative RMSE of ``values`` against ``reference``
    (n, 3), whose per-texel variance is ``reference_variance`` (n, 3)."""
    square = float(np.mean((values - reference) ** 2))
    mean = float(np.mean(reference))
    return np.sqrt(square) / mean, np.sqrt(max(square - float(np.mean(reference_variance)), 0.0)) / mean


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default=str(REPO.parent / "shared" / "scenes"),
                        help="folder of the shared test scenes (holding japanese-classroom/)")
    parser.add_argument("--scale", type=int, default=16, help="the reference's samples over the defaults'")
    args = parser.parse_args(argv)
    path = pathlib.Path(args.scenes) / "japanese-classroom" / "japanese_classroom.glb"
    if not path.exists():
        print(f"error: {path} not found: pass --scenes DIR", file=sys.stderr)
        return 1
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="photon_bake_bench_user_"))
    try:
        import bpy
        import addon_utils
    except ImportError:
        print(f"error: this comparison needs the bpy module; {sys.executable} has none (use .venv)", file=sys.stderr)
        return 1
    from bench import timed_bake
    from cycles_classroom import load_classroom
    from photon_bake.blender.extract import extract

    if addon_utils.enable("photon_bake", default_set=True, handle_error=None) is None:
        print("error: the photon_bake add-on could not be enabled", file=sys.stderr)
        return 1
    load_classroom(path)
    extracted = extract(bpy.context)
    scene, settings = extracted.scene, extracted.settings
    print(f"== Japanese classroom (glTF import) at the defaults against {args.scale}× the samples", flush=True)

    defaults, seconds, post_share = [], [], []
    for seed in DEFAULT_SEEDS:
        result, wall, _ = timed_bake(scene, replace(settings, seed=seed))
        post = sum(result.stats.post_seconds.get(name, 0.0) for name in ("denoise", "stitch")) / max(
            sum(result.stats.post_seconds.values()), 1e-9) * result.stats.seconds.get("post", 0.0)
        defaults.append((maps_of(result, final=True), maps_of(result, final=False)))
        seconds.append(wall)
        post_share.append(post / wall)
        print(f"  default    seed {seed}: {wall:.1f} s ({settings.photons:,} photons, {settings.direct_samples} "
              f"direct / {settings.gather_samples} gather samples per texel; denoise + stitch {post:.1f} s)",
              flush=True)
        del result
    references, ref_seconds, cache = reference_bakes(scene, settings, args.scale)

    names = list(references[0])
    for bake in [references[1]] + [m for pair in defaults for m in pair]:
        for n in names:
            if bake[n][0].shape != references[0][n][0].shape:
                print(f"error: {n}'s map is {bake[n][0].shape} in one bake and {references[0][n][0].shape} in "
                      "another: the unwrap differs between the bakes", file=sys.stderr)
                return 1
    where = {n: references[0][n][1] & references[1][n][1] & defaults[0][1][n][1] & defaults[1][1][n][1]
             for n in names}
    r1, r2 = stacked(references[0], names, where), stacked(references[1], names, where)
    reference, variance = (r1 + r2) / 2, (r1 - r2) ** 2 / 4
    figures = {"texels": int(sum(w.sum() for w in where.values())), "seconds": seconds,
               "reference_seconds": ref_seconds, "reference_cache": cache, "scale": args.scale,
               "post_share": post_share, "denoised": [], "raw": []}
    for final, raw in defaults:
        figures["denoised"].append(relative_rmse(stacked(final, names, where), reference, variance))
        figures["raw"].append(relative_rmse(stacked(raw, names, where), reference, variance))
    ref_noise = float(np.sqrt(np.mean((r1 - r2) ** 2) / 2) / np.mean(reference))
    worst = max(e[1] for e in figures["denoised"])
    met = "met" if worst <= TARGET_RMSE and max(post_share) <= TARGET_POST_SHARE else "NOT met"
    print(f"  texels     {figures['texels']:,} valid in all four bakes; one reference bake's own noise "
          f"{ref_noise * 100:.2f} % per texel")
    for seed, (raw, den) in zip(DEFAULT_SEEDS, zip(figures["raw"], figures["denoised"])):
        print(f"  seed {seed}     raw {raw[0] * 100:.2f} % ({raw[1] * 100:.2f} % without the reference's noise), "
              f"denoised {den[0] * 100:.2f} % ({den[1] * 100:.2f} %)")
    print(f"  target     denoised ≤ {TARGET_RMSE * 100:.1f} % with denoise + stitch ≤ {TARGET_POST_SHARE * 100:.0f} % "
          f"of the bake ({max(post_share) * 100:.1f} %): {met}")
    figures["reference_noise"] = ref_noise
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
