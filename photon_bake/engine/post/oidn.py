"""The optional Open Image Denoise path: ``denoiser='OIDN'`` runs OIDN's ``RTLightmap`` filter on an object's map.

OIDN is not bundled: it comes from the Python package ``pyoidn`` (2.5.1.0, wheels of 48–88 MB, too large to ship
with the extension), which the user installs when they want it (``OIDN_HELP`` says how); without it the built-in
NLM denoiser is the one to use. ``RTLightmap`` is OIDN's network for HDR lightmaps: it takes the colour image only
(no albedo, normal or mask input), so every texel of the image reaches the result. Texels without a trusted value
are therefore first given their own chart's values (``fill_from_charts``): left empty they would darken chart
edges, and values from a neighbouring chart would carry its light across the gap. The map's units (whatever the
bake stores, e.g. irradiance in W/m²) pass through unchanged: OIDN scales HDR input by its own exposure estimate
and undoes it on output.
"""

from __future__ import annotations

import functools
import importlib
import sys

import numpy as np

from ..errors import BakeError

OIDN_HELP = (
    "The OIDN denoiser needs the Python package pyoidn (Open Image Denoise; not bundled, as its wheels are "
    "50-90 MB). Install it into Blender's Python: "
    "\"<blender's python>\" -m pip install pyoidn, "
    "where <blender's python> is sys.executable inside Blender (or what "
    "blender --background --python-expr \"import sys; print(sys.executable)\" prints); "
    "for the command-line baker and its workers, install it into the Python environment they run in. "
    "Then restart Blender. Otherwise choose the built-in denoiser, NLM."
)

# 8-neighbours as (dy, dx); like ``..dilate``, a texel takes the mean of its usable side neighbours if it has any,
# else of its usable diagonal ones.
_SIDES = ((0, 1), (0, -1), (1, 0), (-1, 0))
_DIAGONALS = ((1, 1), (1, -1), (-1, 1), (-1, -1))


@functools.cache
def oidn_available() -> bool:
    """Whether ``pyoidn`` can be imported. Only imports it (its native library loads on first use); the answer is
    cached for the process (``oidn_available.cache_clear()`` asks again)."""
    try:
        importlib.import_module("pyoidn")
    except ImportError:
        return False
    return True


def fill_from_charts(value: np.ndarray, valid: np.ndarray, chart: np.ndarray) -> np.ndarray:
    """``value`` (H, W, 3) with every texel filled from the ``valid`` (H, W) ones, each chart's from that chart.

    Ring by ring, as ``..dilate`` grows a map, every empty texel next to filled ones takes the mean of the usable
    ones among them (sides first, else diagonals). A texel of chart c (``chart`` (H, W) int, −1 for none) can use
    only neighbours carrying chart c's values; a texel of no chart can use any, and carries chart c's values when
    all it used did (else no chart's). So values move through chart-less gutter texels but never into another
    chart's texels. Texels that no ring can reach that way (a chart with no valid texel, or one cut off by
    another chart's values) are filled afterwards from any neighbour. Values of invalid texels are never read;
    where no texel is valid the result is all zero. Returns a new float32 array.
    """
    h, w, channels = value.shape
    stride = w + 2
    # Flat arrays over the image with a one-texel border that is never filled, so neighbours are fixed offsets.
    filled = np.zeros((h + 2, w + 2), bool)
    filled[1:-1, 1:-1] = valid
    known = np.zeros((h + 2, w + 2, channels), np.float32)
    known[1:-1, 1:-1] = np.where(valid[..., None], value, 0.0)
    label = np.full((h + 2, w + 2), -1, np.int64)
    label[1:-1, 1:-1] = chart
    # ``owner``: the chart whose values a filled texel carries (−1: none, or several).
    owner = label.copy()
    inside = np.zeros((h + 2, w + 2), bool)
    inside[1:-1, 1:-1] = True
    filled, known, label, owner, inside = (a.reshape(-1) for a in (filled, known, label, owner, inside))
    known = known.reshape(-1, channels)
    sides = np.array([dy * stride + dx for dy, dx in _SIDES])
    diagonals = np.array([dy * stride + dx for dy, dx in _DIAGONALS])
    neighbours = np.concatenate([sides, diagonals])

    def grow(candidates: np.ndarray, by_chart: bool) -> np.ndarray:
        """Fill the ``candidates`` (flat indices) that have usable neighbours; returns those filled."""
        around = candidates[:, None] + neighbours
        usable = filled[around]
        if by_chart:
            own = label[candidates]
            usable &= (own[:, None] == -1) | (owner[around] == own[:, None])
        use_sides = usable[:, :4].any(axis=1)
        used = usable.copy()
        used[use_sides, 4:] = False
        used[~use_sides, :4] = False
        count = used.sum(axis=1)
        take = count > 0
        candidates, around, used, count = candidates[take], around[take], used[take], count[take]
        known[candidates] = (known[around] * used[..., None]).sum(axis=1) / count[:, None]
        # a chart's texel carries its chart's values; a chart-less one those of the single chart it took from
        lowest = np.where(used, owner[around], np.iinfo(np.int64).max).min(axis=1)
        highest = np.where(used, owner[around], -1).max(axis=1)
        own = label[candidates]
        owner[candidates] = np.where(own >= 0, own, np.where(lowest == highest, lowest, -1))
        filled[candidates] = True
        return candidates

    slot = np.zeros(len(filled), np.int64)

    def next_to(texels: np.ndarray) -> np.ndarray:
        """The empty image texels next to ``texels`` (flat indices, each once)."""
        near = (texels[:, None] + neighbours).ravel()
        near = near[inside[near] & ~filled[near]]
        # keep each index's last occurrence: O(len) where np.unique would sort
        order = np.arange(len(near))
        slot[near] = order
        return near[slot[near] == order]

    def empty_next_to_filled() -> np.ndarray:
        """The empty image texels with a filled neighbour, from one pass over the image."""
        grid = filled.reshape(h + 2, w + 2)
        near = np.zeros((h, w), bool)
        for dy, dx in _SIDES + _DIAGONALS:
            near |= grid[1 + dy:h + 1 + dy, 1 + dx:w + 1 + dx]
        y, x = np.nonzero(near & ~grid[1:-1, 1:-1])
        return (y + 1) * stride + x + 1

    if not filled.any():
        return np.zeros((h, w, channels), np.float32)
    # Chart by chart first; then any neighbour for what that could not reach. A ring's fills make only the
    # texels next to them fillable, so each further ring looks at those alone.
    for by_chart in (True, False):
        candidates = empty_next_to_filled()
        while len(candidates):
            candidates = next_to(grow(candidates, by_chart))
    return known.reshape(h + 2, w + 2, channels)[1:-1, 1:-1].copy()


def denoise_oidn(value: np.ndarray, valid: np.ndarray, chart: np.ndarray, *, threads: int = 1) -> np.ndarray:
    """OIDN ``RTLightmap`` applied to one object's map. Returns (H, W, 3) float32, zero on invalid texels.

    ``value`` (H, W, 3) float: the map, in any linear unit (HDR, not negative); ``valid`` (H, W) bool: the texels
    whose values are trusted (the others never influence the result); ``chart`` (H, W) int64: each covered texel's
    chart label (−1 none). The whole image is filled from the valid texels, each chart from itself
    (``fill_from_charts``), before the filter. ``threads``: OIDN's thread count; 1 by default, as the bake runs one
    worker process per core and more threads per process would only contend for the same cores (0: all cores,
    for a single process). Raises ``BakeError`` when pyoidn is missing or OIDN fails.
    """
    if not oidn_available():
        raise BakeError(f"pyoidn is not installed in the Python that runs the bake ({sys.executable}). {OIDN_HELP}")
    import pyoidn

    valid = np.asarray(valid, bool)
    color = np.ascontiguousarray(fill_from_charts(value, valid, chart), np.float32)
    out = np.zeros_like(color)
    if not valid.any():
        return out
    try:
        device = pyoidn.Device(pyoidn.OIDN_DEVICE_TYPE_CPU)
    except OSError as error:  # the native library is loaded here, on first use
        raise BakeError(f"pyoidn is installed but its Open Image Denoise library cannot be loaded ({error}). "
                        f"{OIDN_HELP}") from error
    try:
        device.set_int("numThreads", int(threads))
        # OIDN binds its threads to hardware threads by default, as if it had the machine to itself; the workers
        # share the cores, so placement is left to the operating system.
        device.set_bool("setAffinity", False)
        device.commit()
        _raise_on_error(device, "starting the device")
        flt = pyoidn.Filter(device, pyoidn.OIDN_FILTER_TYPE_RT_LIGHTMAP)
        try:
            flt.set_image(pyoidn.OIDN_IMAGE_COLOR, color, pyoidn.OIDN_FORMAT_FLOAT3)
            flt.set_image(pyoidn.OIDN_IMAGE_OUTPUT, out, pyoidn.OIDN_FORMAT_FLOAT3)
            flt.commit()
            _raise_on_error(device, "setting up the RTLightmap filter")
            flt.execute()
            _raise_on_error(device, "running the RTLightmap filter")
        finally:
            flt.release()
    finally:
        device.release()
    out[~valid] = 0.0
    return out


def _raise_on_error(device, doing: str) -> None:
    """Raise ``BakeError`` if OIDN reported an error on ``device`` (it keeps the first one until asked)."""
    message = device.get_error()
    if message:
        raise BakeError(f"Open Image Denoise failed while {doing}: {message}")
