"""The normalize pass: summed deposits per texel → lightmap values, in the two forms the estimators use.

``irradiance_over_pi`` (PHYSICAL): every photon's power is a flux estimate of the whole scene's emission, so
the irradiance of a texel is E = Σ power / (photons · texel area) W/m², and the lightmap holds E/π (what Cycles'
Diffuse bake without Color stores: the outgoing radiance of a white diffuse surface, W/(m²·sr)).
``brightest_to_one`` (PAPER): flux / texel area, then each channel divided by its maximum over every texel of
every object, so the brightest texel is exactly 1 per channel.
"""

from __future__ import annotations

import numpy as np


def flux_per_area(flux: np.ndarray, area_m2: np.ndarray) -> np.ndarray:
    """(H, W, 3) flux / area for covered texels, 0 elsewhere; ``flux`` is (H·W, 3), ``area_m2`` (H, W)."""
    h, w = area_m2.shape
    out = np.zeros((h, w, 3), np.float64)
    covered = area_m2 > 0
    out[covered] = flux.reshape(h, w, 3)[covered] / area_m2[covered][:, None]
    return out


def irradiance_over_pi(fluxes: list[np.ndarray], areas: list[np.ndarray], photons: int) -> list[np.ndarray]:
    """E/π per texel (W/(m²·sr)) from each object's summed photon power (W) and texel areas (m²)."""
    return [(flux_per_area(f, a) / (photons * np.pi)).astype(np.float32) for f, a in zip(fluxes, areas)]


def brightest_to_one(fluxes: list[np.ndarray], areas: list[np.ndarray]) -> list[np.ndarray]:
    """Flux per area divided by its per-channel maximum over all objects (brightest texel = 1 per channel)."""
    density = [flux_per_area(f, a) for f, a in zip(fluxes, areas)]
    peak = np.max([d.reshape(-1, 3).max(axis=0) for d in density], axis=0)
    peak = np.where(peak > 0, peak, 1.0)
    return [(d / peak).astype(np.float32) for d in density]
