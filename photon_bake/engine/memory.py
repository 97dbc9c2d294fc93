"""The bake's memory model: how many bytes a lightmap texel costs and how much memory is free.

One model for every caller: the Blender glue checks its estimate of the texel count before the bake starts, the
engine checks the exact count once the maps are laid out.
"""

from __future__ import annotations

import os

from .errors import BakeError

BYTES_PER_TEXEL = 24 * 3 + 8 + 1 + 12 * 3 + 16 + 12
"""Bytes per texel whatever the worker count: the merged float64 RGB tally (24), the texel area (8), the coverage
(1), three float32 RGB copies (normalized, dilated, written; 36), the float32 RGBA image the caller keeps (16) and
the trace plan's texel centres (float32 xyz: 12, ``TracePlan.centre_m``)."""

BYTES_PER_TEXEL_PER_WORKER = 24 + 12
"""Bytes per texel that every worker process adds: its own float64 RGB tally and its copy of the plan's texel
centres."""

BYTES_PER_TEXEL_GATHERED = 2 * 8 * 18 + 8 * 5 + 24 * 4 + 8 * 2 + 12 * 3 + 88
"""Bytes per texel that gathering the light adds: two merged 18-channel float64 tallies, the direct pass's and
its second look at shadow edges (``gather.CHANNELS["direct"]``, ``texel_light.direct_pass``: 288), the photon
tally's five more channels (the second half and both halves' deposit counts, ``TraceRules.halves``: 40), the direct light from the lights and from the world, the indirect and the summed
irradiance (float64 RGB each), the open weight and open fraction (float64 each), the irradiance map the final
gather reads (float32 RGB, shared by the workers), the result's two passes (float32 RGB each) and the raw maps the
post-passes and Refine read (``RawMap``: two passes, their variances, the guides, the charts: 88)."""

BYTES_PER_TEXEL_GATHERED_PER_WORKER = 8 * 18 + 8 * 5
"""Bytes per texel that every worker adds while gathering: its 18-channel float64 tally (the direct pass's,
``gather.CHANNELS``; the final gather's has 10), and its photon tally's five more channels. (The final gather's photon tally also holds a row per triangle for the
back faces, 64 bytes per triangle in every process, which this per-texel model leaves out: the triangles are far
fewer than the texels, 104 k against 3.4 M in the classroom.)"""

FREE_FRACTION = 0.8
"""Share of the free memory a bake may plan to use; the rest is left to Blender and the system."""


def available_memory_bytes() -> int | None:
    """Memory the bake can still use: Linux's MemAvailable (free memory plus reclaimable caches), else the free
    physical pages; None where neither is known."""
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def bytes_needed(texels: int, workers: int, gathered: bool = True) -> int:
    """Bytes a bake of ``texels`` texels in ``workers`` worker processes needs; ``gathered``: with the gathering
    passes."""
    per_worker = BYTES_PER_TEXEL_PER_WORKER + (BYTES_PER_TEXEL_GATHERED_PER_WORKER if gathered else 0)
    fixed = BYTES_PER_TEXEL + (BYTES_PER_TEXEL_GATHERED if gathered else 0)
    return int(texels) * (fixed + per_worker * max(1, int(workers)))


def check_memory(texels: int, workers: int, largest: str = "", available: int | None = None,
                 gathered: bool = True) -> None:
    """Raise ``BakeError`` when ``texels`` texels do not fit in the free memory (``available`` bytes, measured
    when None). ``largest`` names the biggest map for the message (e.g. "object 'Floor' at 2048×2048 texels")."""
    available = available_memory_bytes() if available is None else available
    need = bytes_needed(texels, workers, gathered)
    if available is None or need <= FREE_FRACTION * available:
        return
    where = f"; the largest is {largest}" if largest else ""
    raise BakeError(f"The lightmaps need {texels:,} texels (about {need / 2**30:.1f} GiB), more memory than the "
                    f"{FREE_FRACTION * available / 2**30:.1f} GiB a bake may use{where}. Lower Texels per Metre, "
                    "Max Resolution or the object's own resolution (Object ▸ Photon Bake), or use fewer workers.")
