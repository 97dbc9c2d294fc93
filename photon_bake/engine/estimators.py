"""The photon estimators, one class each, chosen by name from ``ESTIMATORS``: what a photon carries, what it
deposits at a hit, how it survives Russian roulette, and how the tally becomes lightmap values.

Both deposit at front-face hits only (back faces reflect but do not deposit); the transport loop
(``transport.PhotonTracer``) calls these methods on whole (3, n) rows of photons.

* ``PHYSICAL``: a photon carries flux in watts. At a hit it deposits its flux in the texel; the reflected flux is
  ``power · albedo``; it survives with probability q = rule(power·albedo) / rule(power) and is reweighted by 1/q,
  so the expected tally is unbiased. Texel irradiance E = tally / (photons · texel area); the map holds E/π.
* ``PAPER`` (Bigler, Shirley, Parker, "Radiosity Using Photon Maps"): a photon carries its light's colour c,
  scaled so its brightest channel is 1. At a hit it deposits c·albedo; its new colour is c·albedo·cosθ (θ to
  the normal of the incoming direction); it survives with probability rule(new colour), without reweighting. The
  maps are the flux per area divided by its per-channel maximum.

A third estimator is one more class with these methods, added to ``ESTIMATORS``.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np


def _max(c: np.ndarray) -> np.ndarray:
    return np.maximum(np.maximum(c[0], c[1]), c[2])


def _mean(c: np.ndarray) -> np.ndarray:
    return (c[0] + c[1] + c[2]) / np.float32(3)


_REDUCE = {"MAX": _max, "MEAN": _mean}


class PhysicalEstimator:
    """Unbiased flux transport in watts (the default; it matches Cycles)."""

    name: ClassVar[str] = "PHYSICAL"
    default_survival: ClassVar[str] = "MAX"
    map_unit: ClassVar[str] = "E/π in W/(m²·sr)"
    uses_cosine: ClassVar[bool] = False  # whether ``survival`` needs cos_in

    def __init__(self, survival: str = "AUTO"):
        self.reduce = _REDUCE[self.default_survival if survival == "AUTO" else survival]

    def carried(self, power: np.ndarray) -> np.ndarray:
        """What a photon carries, from its flux estimate ``power`` (3, n) W: the flux itself."""
        return power

    def deposit(self, carried: np.ndarray, reflected: np.ndarray) -> np.ndarray:
        """What a hit adds to the tally, from what the photon carries and ``reflected`` = carried · albedo."""
        return carried

    def survival(self, carried: np.ndarray, reflected: np.ndarray, cos_in: np.ndarray) -> np.ndarray:
        """Survival probability (n,) in [0, 1]; ``reflected`` (3, n) becomes what survivors carry before
        ``reweight``. ``cos_in`` (n,): |cos| of the incoming direction to the normal, or None unless
        ``uses_cosine``. A photon of zero power (a dead one) gets 0."""
        p = self.reduce(reflected)
        p /= np.maximum(self.reduce(carried), np.float32(1e-30))
        return np.minimum(p, np.float32(1), out=p)

    def reweight(self, survivors: np.ndarray, p: np.ndarray) -> None:
        """Divide what each survivor carries (3, m) by its survival probability ``p`` (m,), in place."""
        survivors /= p

    def lightmaps(self, fluxes: list[np.ndarray], areas: list[np.ndarray], photons: int) -> list[np.ndarray]:
        """Lightmap values per object from the summed deposits (H·W, 3) and texel areas (H, W) m²."""
        return irradiance_over_pi(fluxes, areas, photons)


class PaperEstimator:
    """The paper's photon colours, normalized to the brightest texel."""

    name: ClassVar[str] = "PAPER"
    default_survival: ClassVar[str] = "MEAN"
    map_unit: ClassVar[str] = "reflected light, brightest texel 1 per channel"
    uses_cosine: ClassVar[bool] = True

    def __init__(self, survival: str = "AUTO"):
        self.reduce = _REDUCE[self.default_survival if survival == "AUTO" else survival]

    def carried(self, power: np.ndarray) -> np.ndarray:
        """The light's colour with its brightest channel 1: the flux estimate divided by its largest channel
        (every light's photons carry power ∝ its colour; black stays black)."""
        peak = _max(power)
        return power / np.where(peak > 0, peak, np.float32(1))

    def deposit(self, carried: np.ndarray, reflected: np.ndarray) -> np.ndarray:
        return reflected

    def survival(self, carried: np.ndarray, reflected: np.ndarray, cos_in: np.ndarray) -> np.ndarray:
        reflected *= cos_in
        return np.minimum(self.reduce(reflected), np.float32(1))

    def reweight(self, survivors: np.ndarray, p: np.ndarray) -> None:
        """The paper does not reweight survivors."""

    def lightmaps(self, fluxes: list[np.ndarray], areas: list[np.ndarray], photons: int) -> list[np.ndarray]:
        return brightest_to_one(fluxes, areas)


ESTIMATORS = {e.name: e for e in (PhysicalEstimator, PaperEstimator)}
"""Estimator classes by method name (``BakeSettings.method``)."""


def estimator(method: str, survival: str = "AUTO"):
    """The estimator for ``method`` with its survival rule (``AUTO``: the method's own)."""
    return ESTIMATORS[method](survival)


# The two forms in which the estimators turn summed deposits per texel into lightmap values.
#
# ``irradiance_over_pi`` (PHYSICAL): every photon's power is a flux estimate of the whole scene's emission, so
# the irradiance of a texel is E = Σ power / (photons · texel area) W/m², and the lightmap holds E/π (what Cycles'
# Diffuse bake without Color stores: the outgoing radiance of a white diffuse surface, W/(m²·sr)).
# ``brightest_to_one`` (PAPER): flux / texel area, then each channel divided by its maximum over every texel of
# every object, so the brightest texel is exactly 1 per channel.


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
