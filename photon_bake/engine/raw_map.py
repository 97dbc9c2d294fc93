"""One object's raw bake (``RawMap``): the normalize pass's output and the post-passes' input, everything the
denoiser, the dilation and the seam stitching read, and the file it is kept in beside the lightmap so that
Refine can run those passes again without tracing (.npz, read without pickle)."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

FILE_SUFFIX = ".photon_bake_raw.npz"
"""The raw bake's file name ends so, beside the object's lightmap image."""

_FORMAT = 1  # bumped when the file's arrays change meaning


@dataclass(frozen=True)
class RawMap:
    """One object's map before the post-passes (H × W texels, row 0 = bottom, map values in W/(m²·sr)).

    ``uv`` (T, 3, 2) float32 the lightmap UVs; ``corners_m`` (T, 3, 3) float32 the world corners and
    ``corner_normals`` (T, 3, 3) float32 (or None: flat) the shading normals of the object's triangles, which
    the seam stitching reads; ``covered``, ``valid`` (H, W) bool texels with surface, and with a baked value;
    ``texel_area_m2`` (H, W) float64 and ``open_fraction`` (H, W) float32 (see ``bake.Lightmap``); ``chart``
    (H, W) int64 each covered texel's chart (−1 none); the denoiser's guides ``position_m`` (H, W, 3) the texel's
    mean world position and ``normal`` (H, W, 3) its mean unit shading normal (zero where not measured);
    ``direct`` (H, W, 3) the direct pass's value or None (the photon histogram alone), ``indirect`` (H, W, 3)
    the rest (the whole map where ``direct`` is None), and ``direct_variance``, ``indirect_variance`` (H, W)
    the variance of each one's luminance (W/(m²·sr))². ``filterable``: whether the post-passes may change the
    values (False for the paper's method, whose maps are the paper's). ``padding``: the gutter dilation
    fills, texels."""

    name: str
    width: int
    height: int
    uv: np.ndarray
    corners_m: np.ndarray
    corner_normals: np.ndarray | None
    covered: np.ndarray
    valid: np.ndarray
    texel_area_m2: np.ndarray
    open_fraction: np.ndarray
    chart: np.ndarray
    position_m: np.ndarray
    normal: np.ndarray
    direct: np.ndarray | None
    direct_variance: np.ndarray | None
    indirect: np.ndarray
    indirect_variance: np.ndarray
    filterable: bool = True
    padding: int = 2

    @property
    def open_area_m2(self) -> np.ndarray:
        """(H, W) float64 the open part of each texel's surface, m²: what a chart's flux is summed over."""
        return self.texel_area_m2 * self.open_fraction

    def relative_errors(self) -> np.ndarray:
        """(n,) the relative standard error (standard deviation / value, of the luminance) of each valid texel
        with light, before denoising."""
        value = self.indirect if self.direct is None else self.direct + self.indirect
        variance = self.indirect_variance if self.direct is None else self.direct_variance + self.indirect_variance
        luminance = value.mean(axis=-1)
        keep = self.valid & (luminance > 0)
        return np.sqrt(np.maximum(variance[keep], 0.0)) / luminance[keep]

    def save(self, path: str) -> None:
        """Write the record to ``path`` (.npz); None fields are left out."""
        arrays = {"format": np.array(_FORMAT), "name": np.array(self.name)}
        for f in fields(self):
            if f.name != "name":
                value = getattr(self, f.name)
                if value is not None:
                    arrays[f.name] = np.asarray(value)
        np.savez(path, **arrays)

    @classmethod
    def load(cls, path: str) -> "RawMap":
        """Read a record ``save`` wrote; raises ``ValueError`` for a file of another format."""
        with np.load(path, allow_pickle=False) as data:
            _check_format(data, path)
            values = {}
            for f in fields(cls):
                if f.name == "name":
                    values["name"] = str(data["name"])
                elif f.name in data:
                    values[f.name] = data[f.name][()] if data[f.name].ndim == 0 else data[f.name]
                else:
                    values[f.name] = None
            values["width"], values["height"] = int(values["width"]), int(values["height"])
            values["filterable"], values["padding"] = bool(values["filterable"]), int(values["padding"])
            return cls(**values)


def check_file(path: str) -> None:
    """Raise ``ValueError`` unless ``path`` holds a raw bake of this version (reads only its format number);
    ``OSError`` when it cannot be read."""
    with np.load(path, allow_pickle=False) as data:
        _check_format(data, path)


def _check_format(data, path: str) -> None:
    if "format" not in data or int(data["format"]) != _FORMAT:
        raise ValueError(f"{path} is not a raw bake of this version of photon_bake")
