"""The Cornell box, built from the published Cornell Box data (Cornell University Program of Computer Graphics),
as the built-in demo and benchmark scene.

Coordinates are the published ones in millimetres (y up, camera looking along +z), converted to Blender's
metres with z up: (x, y, z)_cornell → (−x, z, y) / 1000. Reflectances are the usual RGB reductions of the
measured spectra; the light is an emissive quad just below the ceiling with McGuire's radiance (17, 12, 4).
"""

from __future__ import annotations

import numpy as np

from photon_bake.engine.scene import MeshObject, Scene

# name -> list of quads (4 corners each, millimetres, Cornell axes)
QUADS_MM = {
    "floor": [[(552.8, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 559.2), (549.6, 0.0, 559.2)]],
    "ceiling": [[(556.0, 548.8, 0.0), (556.0, 548.8, 559.2), (0.0, 548.8, 559.2), (0.0, 548.8, 0.0)]],
    "back_wall": [[(549.6, 0.0, 559.2), (0.0, 0.0, 559.2), (0.0, 548.8, 559.2), (556.0, 548.8, 559.2)]],
    "right_wall": [[(0.0, 0.0, 559.2), (0.0, 0.0, 0.0), (0.0, 548.8, 0.0), (0.0, 548.8, 559.2)]],
    "left_wall": [[(552.8, 0.0, 0.0), (549.6, 0.0, 559.2), (556.0, 548.8, 559.2), (556.0, 548.8, 0.0)]],
    "short_block": [
        [(130.0, 165.0, 65.0), (82.0, 165.0, 225.0), (240.0, 165.0, 272.0), (290.0, 165.0, 114.0)],
        [(290.0, 0.0, 114.0), (290.0, 165.0, 114.0), (240.0, 165.0, 272.0), (240.0, 0.0, 272.0)],
        [(130.0, 0.0, 65.0), (130.0, 165.0, 65.0), (290.0, 165.0, 114.0), (290.0, 0.0, 114.0)],
        [(82.0, 0.0, 225.0), (82.0, 165.0, 225.0), (130.0, 165.0, 65.0), (130.0, 0.0, 65.0)],
        [(240.0, 0.0, 272.0), (240.0, 165.0, 272.0), (82.0, 165.0, 225.0), (82.0, 0.0, 225.0)],
    ],
    "tall_block": [
        [(423.0, 330.0, 247.0), (265.0, 330.0, 296.0), (314.0, 330.0, 456.0), (472.0, 330.0, 406.0)],
        [(423.0, 0.0, 247.0), (423.0, 330.0, 247.0), (472.0, 330.0, 406.0), (472.0, 0.0, 406.0)],
        [(472.0, 0.0, 406.0), (472.0, 330.0, 406.0), (314.0, 330.0, 456.0), (314.0, 0.0, 456.0)],
        [(314.0, 0.0, 456.0), (314.0, 330.0, 456.0), (265.0, 330.0, 296.0), (265.0, 0.0, 296.0)],
        [(265.0, 0.0, 296.0), (265.0, 330.0, 296.0), (423.0, 330.0, 247.0), (423.0, 0.0, 247.0)],
    ],
    "light": [[(343.0, 548.3, 227.0), (343.0, 548.3, 332.0), (213.0, 548.3, 332.0), (213.0, 548.3, 227.0)]],
}

WHITE = (0.725, 0.71, 0.68)
ALBEDO = {"floor": WHITE, "ceiling": WHITE, "back_wall": WHITE, "short_block": WHITE, "tall_block": WHITE,
          "left_wall": (0.63, 0.065, 0.05), "right_wall": (0.14, 0.45, 0.091), "light": (0.78, 0.78, 0.78)}
LIGHT_RADIANCE = (17.0, 12.0, 4.0)  # W/(m²·sr)
_CENTRE_MM = np.array([278.0, 274.4, 279.6])


def _to_blender_m(points_mm: np.ndarray) -> np.ndarray:
    p = np.asarray(points_mm, dtype=np.float64)
    return np.stack([-p[..., 0], p[..., 2], p[..., 1]], axis=-1) / 1000.0


def quads(name: str) -> np.ndarray:
    """(Q, 4, 3) float64 quads of one part in Blender metres, wound so that the normals face the viewer: walls
    face into the box, blocks face outwards, the light faces down."""
    q_mm = np.array(QUADS_MM[name], dtype=np.float64)
    q = _to_blender_m(q_mm)
    out = []
    for quad_mm, quad in zip(q_mm, q):
        normal = np.cross(quad[1] - quad[0], quad[2] - quad[0])
        inward = _to_blender_m(_CENTRE_MM) - quad.mean(axis=0)
        if name in ("short_block", "tall_block"):
            block_centre = _to_blender_m(q_mm.reshape(-1, 3).mean(axis=0))
            inward = quad.mean(axis=0) - block_centre  # outward from the block
        if name == "light":
            inward = np.array([0.0, 0.0, -1.0])
        out.append(quad if normal @ inward > 0 else quad[::-1])
    return np.array(out)


def cornell_box_scene() -> Scene:
    """The Cornell box as an engine ``Scene``: seven lightmapped parts and an emissive light quad (which is
    not lightmapped itself)."""
    objects = []
    for name in QUADS_MM:
        q = quads(name)
        positions = q.reshape(-1, 3)
        base = 4 * np.arange(len(q))[:, None]
        triangles = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]])
        emission = LIGHT_RADIANCE if name == "light" else (0.0, 0.0, 0.0)
        objects.append(MeshObject(name, positions, triangles, albedo=ALBEDO[name], emission=emission,
                                  bake=name != "light"))
    return Scene(objects)
