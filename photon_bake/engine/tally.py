"""The texel tally: what the photons (or the gathering passes) deposit per texel, summed in float64, and the .npy
file a worker hands it back in."""

from __future__ import annotations

import numpy as np


class FluxTally:
    """Flux deposited per texel, summed in float64.

    ``flux``: (texel_count + 1, channels) the sum of deposited photon powers (W·photons: divide by ``photons``;
    the gathering passes sum weighted irradiance samples and their weights the same way); the last row is the
    dummy texel of objects without a lightmap. It is stored as one row per channel. Deposits are
    buffered (in float64, the sums' type) and added per channel when the buffer fills: with one ``bincount`` when
    there are at least as many deposits as texels, else with ``np.add.at``, whose cost does not grow with the
    texel count (measured at 3.4 M texels, per channel: 7 ms per million random deposits, 12–15 ms per million of
    a classroom bake's own, against 15 ms for every ``bincount``, which always spans all the texels).
    """

    _BUFFER_DEPOSITS = 1 << 18  # 8 MiB of buffer

    def __init__(self, texel_count: int, channels: int = 3):
        self._flux = np.zeros((channels, texel_count + 1))  # float64 texel sums, one row per channel
        self.photons = 0
        self.segments = 0
        self._texel = self._rgb = None  # deposit buffer, allocated by the first deposit
        self._pending = 0

    def add(self, texel: np.ndarray, rgb: np.ndarray, where: np.ndarray) -> None:
        """Deposit ``rgb`` (channels, n) into flat texels ``texel`` (n,) where ``where`` (n,) is true. Given one
        row fewer than the tally has channels, the last channel counts the deposits."""
        n = len(texel)
        if self._texel is None:
            self._texel = np.empty(self._BUFFER_DEPOSITS, np.intp)
            self._rgb = np.empty((len(self._flux), self._BUFFER_DEPOSITS), np.float64)
        if n > self._BUFFER_DEPOSITS:
            raise ValueError(f"at most {self._BUFFER_DEPOSITS} deposits at once, not {n}")
        if self._pending + n > self._BUFFER_DEPOSITS:
            self._flush()
        end = self._pending + n
        self._texel[self._pending:end] = texel
        np.multiply(rgb, where, out=self._rgb[:len(rgb), self._pending:end])
        if len(rgb) < len(self._flux):
            self._rgb[-1, self._pending:end] = where
        self._pending = end

    def add_clustered(self, texel: np.ndarray, values: np.ndarray) -> None:
        """Add ``values`` (channels, n) into flat texels ``texel`` (n,) that lie close together (the sample points
        of consecutive triangles): one ``bincount`` per channel over just the span of texels touched, falling
        back to the buffered ``add`` when the span is much wider than the deposits."""
        if len(texel) == 0:
            return
        first = int(texel.min())
        span = int(texel.max()) - first + 1
        if span > 4 * len(texel):
            for start in range(0, len(texel), self._BUFFER_DEPOSITS):
                end = start + self._BUFFER_DEPOSITS
                self.add(texel[start:end], values[:, start:end], np.ones(len(texel[start:end]), bool))
            return
        local = texel - first
        for c in range(len(self._flux)):
            self._flux[c, first:first + span] += np.bincount(local, values[c], minlength=span)

    def _flush(self) -> None:
        count, texels = self._pending, self._flux.shape[1]
        if count == 0:
            return
        texel = self._texel[:count]
        for c in range(len(self._flux)):
            weights = self._rgb[c, :count]
            if count >= texels:
                self._flux[c] += np.bincount(texel, weights=weights, minlength=texels)
            else:
                np.add.at(self._flux[c], texel, weights)  # float64 into float64: numpy's fast path
        self._pending = 0

    @property
    def flux(self) -> np.ndarray:
        self._flush()
        return self._flux.T

    def save(self, path: str) -> None:
        """Write the texel sums to ``path`` (.npy) for the parent process (``save_tallies``)."""
        save_tallies([self], path)

    def merge_saved(self, path: str, photons: int, segments: int) -> None:
        """Add the texel sums that ``save`` wrote to ``path``, read in place (no copy), and their photon and
        segment counts."""
        rows = np.load(path, mmap_mode="r", allow_pickle=False)
        if rows.shape != self._flux.shape:
            raise ValueError(f"{path} holds a tally of shape {rows.shape}, not {self._flux.shape}")
        self._flush()
        np.add(self._flux, rows, out=self._flux)  # in float64
        del rows  # closes the file (Windows cannot delete an open one)
        self.photons += photons
        self.segments += segments


def save_tallies(tallies: list[FluxTally], path: str) -> None:
    """Write the texel sums of ``tallies`` (of one texel count), their channels one after another, to ``path``
    (.npy) for the parent process, as float32 (half the bytes; 6e-8 relative rounding, far below the Monte Carlo
    noise), converted straight into the file: the parent reads them as one tally of all their channels."""
    for tally in tallies:
        tally._flush()
    channels = sum(len(t._flux) for t in tallies)
    rows = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=(channels, tallies[0]._flux.shape[1]))
    first = 0
    for tally in tallies:
        rows[first:first + len(tally._flux)] = tally._flux
        first += len(tally._flux)
    rows.flush()
    del rows
