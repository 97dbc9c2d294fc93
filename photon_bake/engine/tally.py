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


class OrderedSum:
    """The sum of ``count`` partial tallies that arrive in any order, added in float64 as a pairwise tree over
    their indices (part 2k with part 2k + 1, then those pairs, and so on), so that the result has the same bits
    whatever order they arrive in. A part is the span of columns of a (channels, n) tally that holds anything:
    its first column and its rows."""

    def __init__(self, count: int):
        self.count = count
        self._nodes: dict[tuple[int, int], tuple[int, np.ndarray]] = {}  # (level, index) → part
        self.total: tuple[int, np.ndarray] | None = None

    def add(self, index: int, first: int, rows: np.ndarray) -> None:
        """Add part ``index`` (columns ``first`` … of ``rows``)."""
        part, level = (int(first), np.asarray(rows, np.float64)), 0
        while (1 << level) < self.count:
            sibling = index ^ 1
            if (sibling << level) < self.count:  # the sibling's subtree has parts
                other = self._nodes.pop((level, sibling), None)
                if other is None:
                    self._nodes[(level, index)] = part
                    return
                part = _added(other, part) if sibling < index else _added(part, other)
            index, level = index >> 1, level + 1
        self.total = part

    def save(self, path: str, columns: int) -> None:
        """Write the sum as a (channels, ``columns``) float64 .npy, the form ``FluxTally.merge_saved`` reads."""
        if self.total is None:
            raise ValueError(f"only {self.count - len(self._nodes)} of {self.count} parts arrived")
        first, rows = self.total
        out = np.zeros((len(rows), columns))
        out[:, first:first + rows.shape[1]] = rows
        np.save(path, out)


def _added(left: tuple[int, np.ndarray], right: tuple[int, np.ndarray]) -> tuple[int, np.ndarray]:
    """The sum of two parts, over the union of their spans."""
    first = min(left[0], right[0])
    last = max(left[0] + left[1].shape[1], right[0] + right[1].shape[1])
    if left[0] == right[0] and left[1].shape == right[1].shape:
        return first, left[1] + right[1]
    out = np.zeros((len(left[1]), last - first))
    for start, rows in (left, right):
        out[:, start - first:start - first + rows.shape[1]] += rows
    return first, out
