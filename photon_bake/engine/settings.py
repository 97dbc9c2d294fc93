"""The bake's settings as frozen records: what the caller asks for (``BakeSettings``) and the part the unwrap pass
needs (``UnwrapSettings``).

Field names follow the documented scripting API (``Scene.photon_bake``), so a setting is called the same in a
user's script, the panel, the CLI and the engine. A misspelt field is a ``TypeError``; change a record with
``dataclasses.replace``.
"""

from __future__ import annotations

from dataclasses import dataclass

GATHER_MODES = ("FULL", "DIRECT", "NONE")
"""What is gathered per texel: FULL, the direct light and one final-gather bounce over the photons' indirect light;
DIRECT, the direct light, with the indirect light from the photon histogram; NONE, nothing (the pure photon
histogram)."""

DENOISERS = ("NLM", "OIDN", "NONE")
"""How the gathered maps are denoised: NLM, the built-in variance-aware non-local-means filter; OIDN, Open Image
Denoise's lightmap filter (needs the ``pyoidn`` module); NONE, not at all."""

LIT_SIDES = ("AUTO", "FRONT")
"""Which side of a face is baked: AUTO, the side the light reaches (the back, where the front gets almost none and
the back is clearly lit, decided per region: ``lit_side``); FRONT, the side its normal points to (Cycles' bake)."""

SURVIVAL_RULES = ("AUTO", "MAX", "MEAN")
"""Russian-roulette rules: survival from the MAX or the MEAN of the photon's colour; AUTO lets the method choose."""


@dataclass(frozen=True)
class UnwrapSettings:
    """How lightmaps are laid out: ``texels_per_unit`` texels per metre of surface, maps of at most
    ``max_resolution`` × ``max_resolution`` texels, ``padding`` texels of gutter round every chart."""

    texels_per_unit: float = 20.0
    max_resolution: int = 1024
    padding: int = 2


@dataclass(frozen=True)
class PostSettings:
    """What the post-passes do with a raw map: ``denoiser`` one of ``DENOISERS``, ``denoise_strength`` ≥ 0
    scales the filter (0: off, 1: the default), ``stitch_seams`` whether the UV seams are stitched."""

    denoiser: str = "NLM"
    denoise_strength: float = 1.0
    stitch_seams: bool = True


@dataclass(frozen=True)
class BakeSettings:
    """What to bake and how.

    ``photons``: photons traced in all. ``seed``: the random seed; batch i of ``batch_photons`` photons uses the
    random stream (seed, i), so the maps do not depend on ``workers`` (0: one per core). ``method``: an estimator
    name (``estimators.ESTIMATORS``). ``max_bounces``: surface hits after which a photon stops. ``survival``: one of
    ``SURVIVAL_RULES``. ``texels_per_unit`` (texels per metre), ``max_resolution`` and ``padding`` (texels): the
    layout, see ``UnwrapSettings``. ``gather``: one of ``GATHER_MODES`` (PHYSICAL only; PAPER is always the
    paper's pure histogram). ``direct_samples``: light samples per texel, each a sample of every distant light
    and of one local light and their shadow rays, taken ``gather.light_samples_per_point`` at a time from each of
    its surface points; ``gather_samples``: final-gather rays per texel, cast
    ``gather.FINAL_RAYS_PER_POINT`` from each of its surface points. ``denoiser``, ``denoise_strength`` and
    ``stitch_seams``: the post-passes, see ``PostSettings``. ``lit_side``: one of ``LIT_SIDES``.
    ``scheduler``: where the work runs (``executor.open_executor``): empty for this computer's ``workers``
    processes, ``local:N`` for a Dask cluster of N workers started for the bake, or the ``tcp://`` or ``tls://``
    address of a running Dask scheduler; the maps are the same to float32 rounding.
    """

    photons: int = 8_000_000
    seed: int = 0
    workers: int = 0
    texels_per_unit: float = 20.0
    max_resolution: int = 1024
    method: str = "PHYSICAL"
    max_bounces: int = 64
    survival: str = "AUTO"
    padding: int = 2
    batch_photons: int = 262144
    gather: str = "FULL"
    direct_samples: int = 32
    gather_samples: int = 128
    denoiser: str = "NLM"
    denoise_strength: float = 1.0
    stitch_seams: bool = True
    lit_side: str = "AUTO"
    scheduler: str = ""

    @property
    def gathers_direct(self) -> bool:
        """Whether the direct light is gathered per texel (instead of taken from the photons' first hits)."""
        return self.method == "PHYSICAL" and self.gather in ("FULL", "DIRECT")

    @property
    def gathers_final(self) -> bool:
        """Whether the indirect light is final-gathered per texel."""
        return self.method == "PHYSICAL" and self.gather == "FULL"

    @property
    def unwrap(self) -> UnwrapSettings:
        """The layout part of these settings."""
        return UnwrapSettings(self.texels_per_unit, self.max_resolution, self.padding)

    @property
    def post(self) -> PostSettings:
        """The post-pass part of these settings."""
        return PostSettings(self.denoiser, self.denoise_strength, self.stitch_seams)
