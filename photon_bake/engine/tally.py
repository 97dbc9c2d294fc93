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

    def __init__(self, texel_count: int, channels: int = 3, track_touched: bool = False):
        """``track_touched``: remember which texels got deposits, so that ``take_touched`` can hand over just
        those and the tally can be used again (a cluster task's)."""
        self._flux = np.zeros((channels, texel_count + 1))  # float64 texel sums, one row per channel
        self.photons = 0
        self.segments = 0
        self._texel = self._rgb = None  # deposit buffer, allocated by the first deposit
        self._pending = 0
        self._touched = np.zeros(texel_count + 1, bool) if track_touched else None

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
        if self._touched is not None:
            self._touched[texel] = True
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
        if self._touched is not None:
            self._touched[texel] = True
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

    def take_touched(self) -> tuple[int | np.ndarray, np.ndarray]:
        """The sums of the texels that got deposits since the last call (needs ``track_touched``), as a part for
        ``OrderedSum``: (their first texel, (channels, span) float32) where they fill most of their span, else
        (their texel indices (n,) int32, (channels, n) float32); then those texels, the photon and the segment
        counts are zero again."""
        self._flush()
        texels = np.flatnonzero(self._touched)
        self._touched[texels] = False
        self.photons = self.segments = 0
        if len(texels) == 0:
            return 0, np.zeros((len(self._flux), 0), np.float32)
        first, last = int(texels[0]), int(texels[-1]) + 1
        if 2 * len(texels) >= last - first:
            rows = self._flux[:, first:last].astype(np.float32)
            self._flux[:, first:last] = 0.0
            return first, rows
        rows = self._flux[:, texels].astype(np.float32)
        self._flux[:, texels] = 0.0
        return texels.astype(np.int32), rows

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


class OrderedSum:
    """The sum of ``count`` partial tallies (parts, from ``FluxTally.take_touched``) that arrive in any order,
    added in float64 in the order of their indices: a part that arrives before those ahead of it waits for them,
    so the sum has the same bits whatever order the parts arrive in. (A pairwise tree over the indices would be
    a little more accurate, but merging parts of differing texels costs a copy of their union at every level:
    15 s of the client's CPU for the classroom's direct pass; summed in order, ~200 float64 terms lose about
    1e-14 relative, far below the float32 the parts travel in.)"""

    def __init__(self, count: int, columns: int):
        """``columns``: the tally's texels and its dummy texel."""
        self.count, self.columns = count, columns
        self._next = 0
        self._waiting: dict[int, tuple] = {}
        self.total: np.ndarray | None = None  # (channels, columns) float64, from the first part

    def add(self, index: int, where, rows: np.ndarray) -> None:
        """Add part ``index``: ``rows`` (channels, n) for texels ``where`` (their indices, or the first of n
        consecutive ones)."""
        self._waiting[index] = (where, rows)
        while self._next in self._waiting:
            where, rows = self._waiting.pop(self._next)
            if self.total is None:
                self.total = np.zeros((len(rows), self.columns))
            if isinstance(where, np.ndarray):
                self.total[:, where] += rows  # a part's texels are distinct
            else:
                self.total[:, where:where + rows.shape[1]] += rows
            self._next += 1

    def save(self, path: str) -> None:
        """Write the sum as a (channels, ``columns``) .npy, the form ``FluxTally.merge_saved`` reads, in float32
        as a local worker hands its sum over (``save_tallies``)."""
        if self._next < self.count:
            raise ValueError(f"only {self._next} of {self.count} parts were added in order")
        np.save(path, self.total.astype(np.float32))
