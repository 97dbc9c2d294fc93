"""The photon transport loop: emit, intersect with Embree, deposit into texels, Russian roulette, diffuse bounce.

``PhotonTracer`` traces batches of a ``TracePlan``'s photons against one Embree scene (one per process) and adds
every photon's contribution to a ``FluxTally``; what a photon carries, deposits and how it survives is the
estimator's (``estimators``). Photons are processed as whole numpy arrays, one bounce at a time, with no Python
loop over photons.
"""

from __future__ import annotations

import numpy as np

from . import plan as columns
from .estimators import estimator
from .plan import TracePlan, hit_texels
from .sampling import dot, random_generator, square_to_uniform_sphere, uniform
from .tally import FluxTally
from .texel_centres import separated

ROW_TABLE_LIMIT = 1 << 18
"""Triangles up to which the per-triangle table is gathered row by row (it stays in cache); above, one 64-byte
row per triangle (one cache line per hit), transposed after the gather, is faster."""


class _Wavefront:
    """The state of up to ``size`` photons in flight, as (3, size) float32 rows; a loop uses the first n slots."""

    def __init__(self, size: int):
        self.origin = np.empty((3, size), np.float32)  # m
        self.direction = np.empty((3, size), np.float32)  # any length
        self.power = np.empty((3, size), np.float32)  # what the estimator carries
        self.bounces = np.empty(size, np.int32)  # bounces made so far


class PhotonTracer:
    """Traces photon batches of a ``TracePlan`` against one Embree scene (one per process).

    Photon state is kept as (3, n) float32 arrays (one row per component), so every numpy operation runs over
    long contiguous rows; Embree reads them as (n, 3) transposed views, without copies."""

    def __init__(self, plan: TracePlan, open_fraction: np.ndarray | None = None):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.plan = plan
        self.rules = plan.rules
        self.estimator = estimator(plan.rules.method, plan.rules.survival)
        self.embree = rtcore_scene.EmbreeScene()
        TriangleMesh(self.embree, np.ascontiguousarray(plan.corners, dtype=np.float32))
        self.lights = plan.lights.light_set(plan.surface_offset_m)
        self.table = plan.table
        self.rows_table = np.ascontiguousarray(plan.table.T) if len(plan.table) <= ROW_TABLE_LIMIT else None
        self.fallback = plan.fallback_texel
        self.uncovered = ~plan.covered
        self.back_row = plan.texel_count  # a back face of table row r deposits into row texel_count + r
        # texels the direct pass found partly excluded keep only the deposits on their centre's side of a wall
        self.partly_open = None if open_fraction is None else np.asarray(open_fraction) < 1.0
        self.map_rows = np.ascontiguousarray(plan.table[:, columns.MAP].view(np.int32).T)
        self.offset = np.float32(plan.surface_offset_m)
        # PHYSICAL photons that hit smooth triangles deposit the irradiance about the shading normal
        # (``_shade``); the paper's rules know only face normals
        smooth = plan.smooth_triangles() if plan.rules.method == "PHYSICAL" else np.zeros(0, bool)
        self.smooth = np.concatenate([[False], smooth]) if smooth.any() else None  # per table row
        self.shading_rows = (np.ascontiguousarray(np.pad(plan.shading_rows(), ((0, 0), (1, 0))), np.float32)
                             if self.smooth is not None else None)
        self.wavefront = 32768  # rays per Embree call: large enough to amortise numpy, small enough for cache

    def _lookup(self, tri: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Per-triangle constants of ``tri`` (table rows) into the contiguous (COLUMNS, n) float32 ``out``."""
        if self.rows_table is not None:
            return np.take(self.rows_table, tri, axis=1, mode="clip", out=out)
        points = np.take(self.table, tri, axis=0, mode="clip")
        for k in range(columns.COLUMNS):  # one strided column copy at a time beats numpy's transposing copy
            out[k] = points[:, k]
        return out

    def _shade(self, power: np.ndarray, direction: np.ndarray, d_dot_n: np.ndarray, tri: np.ndarray,
               u: np.ndarray, v: np.ndarray) -> None:
        """Scales the ``power`` (3, n) of the photons whose hits (table rows ``tri``, Embree's barycentrics ``u``,
        ``v``) lie on smooth triangles by cos θ_s / cos θ_g, in place: the cosine of their arrival to the
        interpolated shading normal n_s over that to the face's normal n_g, both on the side they hit, 0 where
        they arrive from below n_s. A photon of flux Φ crossing area A from a direction at θ_g to the face stands
        for radiance Φ / (A cos θ_g dω), which adds Φ cos θ_s / (A cos θ_g) to the irradiance about n_s that the
        gathering passes and Cycles shade with; the reflected flux follows it, so light that bounces off a smooth
        surface leaves it as Cycles' diffuse shading does (Veach's adjoint correction for shading normals)."""
        k = np.flatnonzero(self.smooth.take(tri))
        if len(k) == 0:
            return
        rows = np.take(self.shading_rows, tri.take(k), axis=1)
        b1, b2 = u.take(k), v.take(k)
        shading = rows[0:3] + b1 * rows[3:6] + b2 * rows[6:9]
        d = direction.take(k, axis=1)
        g = d_dot_n.take(k) * np.sqrt(dot(shading, shading))  # both cosines carry |d| alike
        ratio = np.divide(dot(d, shading), g, out=np.zeros_like(g), where=g != 0)
        power[:, k] *= np.maximum(ratio, np.float32(0))

    def _on_centre_side(self, deposits: np.ndarray, texel: np.ndarray, tri: np.ndarray, position: np.ndarray,
                        normal: np.ndarray) -> np.ndarray:
        """``deposits`` (n,) bool without the front-face hits on a partly excluded texel that a wall separates
        from the texel's centre (``texel_centres.separated``): the sunlit ground outside a room is no part of a
        texel of the room's floor that straddles the wall, as the gathering passes leave its points out."""
        near = np.flatnonzero(deposits & self.partly_open.take(texel, mode="clip"))
        if len(near) == 0:
            return deposits
        lifted = position[:, near] + normal[:, near] * self.offset
        texel_m = 1.0 / np.sqrt(np.maximum(self.plan.sample_density.take(tri.take(near)), 1e-30))
        cut, _ = separated(self.embree, self.map_rows, self.plan.centre_m, self.plan.surface_offset_m, lifted,
                           np.ascontiguousarray(normal[:, near]), texel[near], texel_m)
        kept = deposits.copy()
        kept[near[cut]] = False
        return kept

    def _emit(self, into: "_Wavefront", start: int, n: int, rng: np.random.Generator) -> None:
        """Emit ``n`` photons into slots ``start`` … ``start + n − 1`` of ``into``."""
        emitted = self.lights.sample_emission(n, rng)
        end = start + n
        into.origin[:, start:end] = emitted.origin
        into.direction[:, start:end] = emitted.direction
        into.power[:, start:end] = self.estimator.carried(emitted.power)
        into.bounces[start:end] = 0

    def trace_batch(self, batch_index: int, photons: int, tally: FluxTally) -> None:
        """Trace ``photons`` photons drawn from the random stream (seed, ``batch_index``) into ``tally``.

        The photons go through a wavefront of at most ``wavefront`` rays: whenever half of it has died, new
        photons are emitted into it, so Embree and numpy always work on large arrays. The survivors of each
        bounce are gathered into the other of two preallocated wavefronts."""
        rng = random_generator(self.rules.seed, batch_index)
        method = self.estimator
        max_bounces, size = self.rules.max_bounces, self.wavefront
        current, following = _Wavefront(size), _Wavefront(size)
        rows, scratch = np.empty(columns.COLUMNS * size, np.float32), np.empty((3, size), np.float32)
        n, to_emit = 0, photons
        while True:
            if to_emit and n <= size // 2:
                new = min(to_emit, size - n)
                self._emit(current, n, new, rng)
                n, to_emit = n + new, to_emit - new
            if n == 0:
                break
            origin, direction = current.origin[:, :n], current.direction[:, :n]
            power, bounces = current.power[:, :n], current.bounces[:n]
            hit = self.embree.run(origin.T, direction.T, output=1)  # (n, 3) views: embreex reads any strides
            tally.segments += n
            prim, u, v, t = hit["primID"], hit["u"], hit["v"], hit["tfar"]
            missed = np.count_nonzero(prim < 0)
            if missed > 0.3 * n:  # many photons left the scene (sun and sky photons, open scenes): drop them now
                keep = np.flatnonzero(prim >= 0)
                origin, direction, power = origin.take(keep, 1), direction.take(keep, 1), power.take(keep, 1)
                bounces, prim, u, v, t = bounces.take(keep), prim.take(keep), u.take(keep), v.take(keep), t.take(keep)
                n = len(keep)
            # Any other miss has primID −1, u = v = 0 and a finite tfar (1e37): it looks up table row 0 (zero normal
            # and albedo), deposits nothing and dies; its far-away position is never used.
            tri = np.add(prim, 1, dtype=np.intp)  # intp indices take twice as fast as int32
            col = self._lookup(tri, rows[:columns.COLUMNS * n].reshape(columns.COLUMNS, n))
            position = np.multiply(direction, t, out=scratch[:, :n])
            position += origin
            normal = col[columns.NORMAL]
            d_dot_n = dot(direction, normal)
            front = d_dot_n < 0.0
            texel = hit_texels(col, u, v, tri, self.uncovered, self.fallback)
            if self.smooth is not None:
                self._shade(power, direction, d_dot_n, tri, u, v)
            reflected = power * col[columns.ALBEDO]
            deposits = front  # back faces add 0; with gathered direct light, the first hits add 0 too
            if self.rules.deposit_from_bounce:
                deposits = front & (bounces >= self.rules.deposit_from_bounce)
            if self.partly_open is not None:
                deposits = self._on_centre_side(deposits, texel, tri, position, normal)
            if self.rules.back_faces:  # every back-face hit, into its triangle's row after the texels'
                back = ~front & (tri > 0)
                texel = np.where(back, self.back_row + tri, texel)
                deposits = deposits | back
            tally.add(texel, method.deposit(power, reflected), deposits)

            # Russian roulette (and the bounce limit)
            cos_in = np.abs(d_dot_n) / np.sqrt(dot(direction, direction)) if method.uses_cosine else None
            survive_p = method.survival(power, reflected, cos_in)
            survive_p[bounces >= max_bounces] = 0.0
            alive = np.flatnonzero(uniform(rng, n) < survive_p)
            n = len(alive)
            for k in range(3):  # row by row into contiguous slices: gathering into a strided 2-D view is slow
                np.take(reflected[k], alive, out=following.power[k, :n])
                np.take(position[k], alive, out=following.origin[k, :n])
            method.reweight(following.power[:, :n], survive_p.take(alive))
            np.add(bounces.take(alive), 1, out=following.bounces[:n])

            # cosine-distributed diffuse bounce about the facing normal: normal + a uniform unit vector
            facing = normal.take(alive, 1)
            np.negative(facing, out=facing, where=~front.take(alive))
            direction = square_to_uniform_sphere(uniform(rng, n), uniform(rng, n), out=following.direction[:, :n])
            direction += facing
            facing *= self.offset
            following.origin[:, :n] += facing
            current, following = following, current
        tally.photons += photons
