"""What the engine tests share: meshes with known orientation (planes, boxes, spheres), a test material, planar
lightmap UVs, the seed, and the statistics that turn a photon, texel or batch count into a Monte Carlo band
(normal, Poisson, Student's t and F bounds) (no bpy)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from photon_bake.engine.scene import MeshObject, Scene, SunLight

SEED = 20261217
"""The seed of every test's random draws and bakes (see the ``seed``, ``rng`` and ``streams`` fixtures)."""

FALSE_ALARM = 1e-6
"""Chance that one Monte Carlo test fails although the code is right. Each band is sized as if the seed were
random, so a test that passes does so for a reason and not for a lucky seed."""

MATERIAL = {"albedo": 0.5, "emission": 0.0}
"""A grey, non-emissive material for meshes whose shading does not matter."""


def planar_uv(mesh: MeshObject, half_size: float) -> np.ndarray:
    """Existing lightmap UVs (T, 3, 2) mapping the square [−half, half]² of the xy plane onto [0, 1]²."""
    return ((mesh.corners[:, :, :2] + half_size) / (2 * half_size)).astype(np.float32)


def texel_centres(resolution: int, half_size: float) -> tuple[np.ndarray, np.ndarray]:
    """World x, y of texel centres for ``planar_uv`` at ``resolution``² (row 0 = low y)."""
    c = (np.arange(resolution) + 0.5) / resolution * 2 * half_size - half_size
    return np.meshgrid(c, c)


def point_light_texel_means(power_w: float, height_m: float, half_size: float, resolution: int,
                            sub: int = 8) -> np.ndarray:
    """(res, res) the exact texel means of E = I·h/(h² + r²)^{3/2} W/m² on the plane of ``planar_uv`` under a
    point light of ``power_w`` (I = power / 4π) at ``height_m``, by ``sub``×``sub`` sub-sampling of every texel."""
    offsets = (np.arange(sub) + 0.5) / sub - 0.5
    texel = 2 * half_size / resolution
    x, y = texel_centres(resolution, half_size)
    exact = np.zeros_like(x)
    for dx in offsets:
        for dy in offsets:
            xs, ys = x + dx * texel, y + dy * texel
            exact += power_w / (4 * np.pi) * height_m / (height_m**2 + xs**2 + ys**2) ** 1.5
    return exact / sub**2


def normal_bound(tests: int = 1, false_alarm: float = FALSE_ALARM) -> float:
    """z such that ``tests`` standard normal variables all lie within ±z with probability 1 − ``false_alarm``
    (two-sided, Bonferroni): 4.89 for one, 6.11 for a thousand, 6.47 for ten thousand at 1e-6."""
    lo, hi = 0.0, 40.0
    for _ in range(100):  # bisection on P(|Z| > z) = erfc(z/√2)
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if tests * math.erfc(mid / math.sqrt(2.0)) > false_alarm else (lo, mid)
    return hi


def poisson_z_bound(tests: int, counts: np.ndarray) -> np.ndarray:
    """Bound on |z| = |k − λ|/√λ for ``tests`` Poisson counts of means ``counts``: the normal bound plus the
    Cornish–Fisher skewness term (z² − 1)/(6√λ) (the upper tail of a Poisson count is longer)."""
    z = normal_bound(tests)
    return z + (z * z - 1) / (6 * np.sqrt(counts))


def regularized_beta(a: float, b: float, x: float) -> float:
    """I_x(a, b), the regularized incomplete beta function, by its continued fraction (modified Lentz), using
    the symmetry I_x(a, b) = 1 − I_{1−x}(b, a) where the fraction converges slowly."""
    if x <= 0.0 or x >= 1.0:
        return 0.0 if x <= 0.0 else 1.0
    if x > (a + 1.0) / (a + b + 2.0):
        return 1.0 - regularized_beta(b, a, 1.0 - x)
    tiny = 1e-300
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x))
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (tiny if abs(d) < tiny else d)
    h = d
    for m in range(1, 10_000):
        for numerator in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
                          -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1.0 + numerator * d
            d = 1.0 / (tiny if abs(d) < tiny else d)
            c = 1.0 + numerator / c
            c = tiny if abs(c) < tiny else c
            h *= d * c
        if abs(d * c - 1.0) < 1e-15:
            break
    return front * h / a


def f_cdf(f: float, dof1: int, dof2: int) -> float:
    """P(F ≤ f) for Fisher's F with (dof1, dof2) degrees of freedom."""
    return regularized_beta(0.5 * dof1, 0.5 * dof2, dof1 * f / (dof1 * f + dof2))


def t_bound(dof: int, tests: int = 1, false_alarm: float = FALSE_ALARM) -> float:
    """Two-sided bound of Student's t with ``dof`` degrees of freedom that ``tests`` such variables all stay
    within with probability 1 − ``false_alarm`` (a mean's error over the standard error estimated from dof + 1
    independent batches): 5.79 for 39, 5.05 for 199 at 1e-6 (4.89 for a known σ)."""
    lo, hi = 0.0, 1e3
    for _ in range(200):  # t² follows F(1, dof)
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if tests * (1.0 - f_cdf(mid * mid, 1, dof)) > false_alarm else (lo, mid)
    return hi


def quad_mesh(name: str, centre, half_x: float, half_y: float, facing_up: bool = True, **kwargs) -> MeshObject:
    """An axis-aligned rectangle in the plane z = centre[2], normal +z (or −z), 2 triangles."""
    cx, cy, cz = centre
    positions = np.array([[cx - half_x, cy - half_y, cz], [cx + half_x, cy - half_y, cz],
                          [cx + half_x, cy + half_y, cz], [cx - half_x, cy + half_y, cz]])
    triangles = np.array([[0, 1, 2], [0, 2, 3]]) if facing_up else np.array([[0, 2, 1], [0, 3, 2]])
    return MeshObject(name, positions, triangles, **kwargs)


def grid_plane(name: str, half_size: float, cells: int, z: float = 0.0, **kwargs) -> MeshObject:
    """A square plane of ``cells`` × ``cells`` quads in z = ``z``, facing +z (more triangles for xatlas)."""
    c = np.linspace(-half_size, half_size, cells + 1)
    x, y = np.meshgrid(c, c)
    positions = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)
    i = np.arange(cells)
    a = (i[:, None] * (cells + 1) + i[None, :]).ravel()
    triangles = np.concatenate([np.stack([a, a + 1, a + cells + 2], 1), np.stack([a, a + cells + 2, a + cells + 1], 1)])
    return MeshObject(name, positions, triangles, **kwargs)


def box_mesh(name: str, half_size: float, inward: bool = True, **kwargs) -> MeshObject:
    """A closed cube centred at the origin, 12 triangles, normals facing in (or out)."""
    h = half_size
    corners = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)])
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]  # outward
    triangles = []
    for a, b, c, d in faces:
        triangles += [(a, b, c), (a, c, d)]
    triangles = np.array(triangles)
    if inward:
        triangles = triangles[:, ::-1]
    return MeshObject(name, corners, triangles, **kwargs)


def box_on_floor(half_size: float, resolution: int, box_half: float) -> tuple[MeshObject, MeshObject]:
    """A white floor (albedo 0.8) [−half, half]² at z = 0 with ``planar_uv`` at ``resolution``², and a black,
    unbaked cube of half size ``box_half`` m standing on its centre (the buried-area rule's contact)."""
    floor = quad_mesh("floor", (0, 0, 0), half_size, half_size, albedo=0.8, emission=0.0, resolution=resolution)
    floor = replace(floor, lightmap_uv=planar_uv(floor, half_size))
    box = box_mesh("box", box_half, inward=False, albedo=0.0, emission=0.0, bake=False)
    return floor, replace(box, positions=box.positions + (0, 0, box_half))


def icosphere(name: str, radius: float, subdivisions: int, inward: bool = True, **kwargs) -> MeshObject:
    """A geodesic sphere (20·4^subdivisions triangles) with vertices on the sphere of ``radius``."""
    t = (1.0 + 5.0**0.5) / 2.0
    verts = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
             (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
             (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11),
             (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    v = [np.array(p, float) / np.linalg.norm(p) for p in verts]
    for _ in range(subdivisions):
        midpoint, new_faces = {}, []

        def mid(i, j):
            key = (min(i, j), max(i, j))
            if key not in midpoint:
                m = v[i] + v[j]
                v.append(m / np.linalg.norm(m))
                midpoint[key] = len(v) - 1
            return midpoint[key]

        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new_faces += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new_faces
    triangles = np.array(faces)
    if inward:
        triangles = triangles[:, ::-1]
    return MeshObject(name, np.array(v) * radius, triangles, **kwargs)


def black_plane(half: float, res: int, **kwargs) -> MeshObject:
    """A black square of half size ``half`` m facing up at z = 0, with a planar map of ``res``² texels."""
    plane = quad_mesh("plane", (0, 0, 0), half, half, albedo=0.0, emission=0.0, resolution=res, **kwargs)
    return replace(plane, lightmap_uv=planar_uv(plane, half))


def tilted_plane(half: float, res: int, tilt_rad: float, albedo: float = 0.0) -> MeshObject:
    """``black_plane`` of grey ``albedo`` whose every corner normal leans ``tilt_rad`` towards +x."""
    plane = replace(black_plane(half, res), albedo=np.full((2, 3), albedo, np.float32))
    lean = np.array([math.sin(tilt_rad), 0.0, math.cos(tilt_rad)])
    return replace(plane, corner_normals=np.broadcast_to(lean, (len(plane.triangles), 3, 3)))


def turned_blocker_scene(angle_rad: float = 0.0) -> Scene:
    """A black square blocker of half side 0.8 m at 1 m, turned 30° about z, over ``black_plane(2.0, 64)`` (16 m²,
    6.25 cm texels), a sun of 3 W/m² straight down of disc ``angle_rad``: its shadow's edges cross the texels at
    every angle, and the plane's lit share is 1 − 1.6² / 4² = 0.84."""
    turn = math.radians(30.0)
    corners = np.array([[-0.8, -0.8], [0.8, -0.8], [0.8, 0.8], [-0.8, 0.8]])
    rotated = corners @ np.array([[math.cos(turn), math.sin(turn)], [-math.sin(turn), math.cos(turn)]])
    blocker = MeshObject("blocker", np.c_[rotated, np.ones(4)], np.array([[0, 1, 2], [0, 2, 3]]), albedo=0.0,
                         emission=0.0, bake=False)
    return Scene([black_plane(2.0, 64), blocker], [SunLight((0, 0, -1), 3.0, angle_rad=angle_rad)])
