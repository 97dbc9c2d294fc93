"""The extract stage: the Blender scene → ``Extracted`` (the engine's ``Scene`` and ``BakeSettings``, the objects
that get maps, warnings), read from the evaluated depsgraph without changing anything.

``extract`` runs the readers (objects, meshes, materials, lights, world, output folder) and then the engine's
own ``validate`` and memory check; a problem that stops the bake raises ``ExtractError`` naming the object.
"""

from __future__ import annotations

import math

import numpy as np

from ..properties import bake_settings
from ..records import ExtractError, Extracted, Target
from .lights import convert_light
from .materials import MaterialReader, triangle_materials
from .meshes import read_mesh, render_modifiers, topology_of
from .objects import choose_objects
from .output import resolve_output_dir
from .world import world_radiance

WORST_NAMED = 3
"""How many objects the zero-area-faces warning names."""


def extract(context) -> Extracted:
    """Read the scene for a bake. Changes nothing; raises ``ExtractError``."""
    from ...engine.errors import BakeError
    from ...engine.scene import Scene
    from ...engine.validation import validate

    props = context.scene.photon_bake
    settings = bake_settings(props)
    warnings: list[str] = []
    uv_name = props.uv_layer.strip()
    if not uv_name:
        raise ExtractError("The lightmap UV map name is empty: set Photon Bake ▸ UV Map")
    output_dir, info = resolve_output_dir(props.output_dir)
    if info:
        warnings.append(info)

    depsgraph = context.evaluated_depsgraph_get()  # also brings view_layer.objects up to date
    chosen = choose_objects(context.view_layer, props, depsgraph, warnings)
    if not chosen.baked:
        what = "selected " if props.selection == 'SELECTED' else ""
        raise ExtractError(f"No {what}mesh objects to bake: add a mesh (visible in renders, with Object ▸ "
                           "Photon Bake ▸ Bake Lightmap on)")
    reader = MaterialReader(warnings)
    objects, targets = _mesh_objects(chosen, depsgraph, props, uv_name, reader, warnings)
    lights = [light for light in (convert_light(ob.evaluated_get(depsgraph), warnings) for ob in chosen.lights)
              if light is not None]
    scene = Scene(objects=objects, lights=lights, world_radiance=world_radiance(context.scene.world, reader))
    try:
        validate(scene, settings)
        _check_memory(targets, settings)
    except BakeError as exc:
        raise ExtractError(str(exc)) from None
    return Extracted(scene=scene, settings=settings, targets=tuple(targets), warnings=tuple(warnings),
                     output_dir=output_dir)


def _mesh_objects(chosen, depsgraph, props, uv_name, reader, warnings):
    """The engine's mesh objects (baked ones first) and a ``Target`` per baked one."""
    from ...engine.scene import MeshObject

    existing = props.unwrap == 'EXISTING'
    reads = []  # (object, gets a map, MeshRead, kept triangles or None for all)
    skipped: dict[str, int] = {}
    for ob in chosen.baked + chosen.occluders:
        wants_map = ob in chosen.baked
        read = read_mesh(ob, depsgraph, uv_name if wants_map and existing else None)
        if not len(read.tri_verts):
            if wants_map:
                warnings.append(f"Object '{ob.name}' has no faces and gets no lightmap")
            continue
        degenerate = read.degenerate()
        if degenerate.all():
            if wants_map:
                warnings.append(f"Object '{ob.name}': every face has zero area, so it gets no lightmap")
            continue
        if wants_map:
            # the engine keeps zero-area triangles out of the charts and the texel areas; they keep a UV
            if degenerate.any():
                skipped[ob.name] = int(degenerate.sum())
            reads.append((ob, True, read, None))
        else:
            reads.append((ob, False, read, ~degenerate))
    if skipped:
        warnings.append(_skipped_warning(skipped))

    unwrap_like = {} if existing else _shared_unwraps(reads)
    objects, targets = [], []
    for index, (ob, wants_map, read, keep) in enumerate(reads):
        tri_verts = read.tri_verts if keep is None else read.tri_verts[keep]
        tri_material = read.tri_material if keep is None else read.tri_material[keep]
        albedo, emission, two_sided = triangle_materials(reader, read.materials, tri_material)
        resolution = int(ob.photon_bake.resolution) if wants_map else 0
        objects.append(MeshObject(name=ob.name, positions=read.positions.astype(np.float32), triangles=tri_verts,
                                  albedo=albedo, emission=emission, bake=wants_map, resolution=resolution,
                                  lightmap_uv=read.lightmap_uv, emission_two_sided=two_sided,
                                  unwrap_like=unwrap_like.get(index),
                                  corner_normals=read.corner_normals if wants_map else None))
        if not wants_map:
            continue
        # the user's own UV map travels through the modifiers at render time; generated UVs need a mesh copy
        evaluated = read.changes_topology and not existing
        modifiers = render_modifiers(ob) if evaluated else ()
        if evaluated:
            warnings.append(f"Object '{ob.name}': its modifiers ({', '.join(modifiers)}) change the mesh "
                            "topology, so the evaluated mesh is baked into a copy with them applied, which "
                            "replaces the object's mesh and turns the modifiers off (Clear restores both)")
        targets.append(Target(object_name=ob.name, mesh_name=ob.data.name, index=index, tri_loops=read.tri_loops,
                              tri_poly=read.tri_poly, topology=topology_of(ob.data), bake_topology=read.topology,
                              resolution=resolution, uv_layer=uv_name, existing_uv=existing,
                              area_m2=float(read.triangle_areas().sum()), evaluated=evaluated,
                              modifiers=modifiers))
    return objects, targets


def _skipped_warning(skipped: dict[str, int]) -> str:
    worst = sorted(skipped.items(), key=lambda kv: (-kv[1], kv[0]))
    named = ", ".join(f"'{name}' ({n})" for name, n in worst[:WORST_NAMED])
    more = f" and {len(worst) - WORST_NAMED} more" if len(worst) > WORST_NAMED else ""
    total = sum(skipped.values())
    objects = "object" if len(skipped) == 1 else "objects"
    return (f"{total} zero-area faces in {len(skipped)} {objects} were skipped: they get no texels and take "
            f"their neighbours' lightmap UVs (most in {named}{more})")


def _shared_unwraps(reads) -> dict[int, int]:
    """Objects sharing one mesh share its lightmap UV map, so they must share one unwrap: the first baked object
    of each such mesh unwraps and the others reuse its layout (index → index of the first), each with its own
    map. Instances may be rotated or scaled, which xatlas would chart differently. Objects whose modifiers
    change the topology get their own mesh copy and unwrap on their own."""
    first: dict[str, int] = {}
    like: dict[int, int] = {}
    for index, (ob, wants_map, read, _keep) in enumerate(reads):
        if not wants_map or read.changes_topology:
            continue
        mesh = ob.data.name
        if mesh not in first:
            first[mesh] = index
            continue
        lead_ob, _, lead, _ = reads[first[mesh]]
        if not np.array_equal(read.tri_loops, lead.tri_loops):
            raise ExtractError(f"Objects '{lead_ob.name}' and '{ob.name}' share mesh '{mesh}' but their modifiers "
                               "triangulate it differently (or one of them is mirrored); make them single user "
                               "(Object ▸ Relations ▸ Make Single User)")
        like[index] = first[mesh]
    return like


def _estimate_side(target: Target, settings) -> int:
    """The lightmap side the unwrap will choose, estimated from the surface area (charts fill ~64 % of a map)."""
    if target.resolution > 0:
        return target.resolution
    side = math.ceil(math.sqrt(max(target.area_m2, 0.0)) * settings.texels_per_unit * 1.25) + 4
    return max(4, min(int(settings.max_resolution), side))


def _check_memory(targets, settings) -> None:
    """The engine's memory check on the estimated texel count, before any work starts (with the gathering
    passes' memory when the settings gather)."""
    from ...engine.memory import check_memory
    from ...engine.workers import default_worker_count

    if not targets:
        return
    sides = [_estimate_side(t, settings) for t in targets]
    largest = int(np.argmax(sides))
    check_memory(sum(s * s for s in sides), settings.workers or default_worker_count(),
                 largest=f"object '{targets[largest].object_name}' at {sides[largest]}×{sides[largest]} texels",
                 gathered=settings.gathers_direct)
