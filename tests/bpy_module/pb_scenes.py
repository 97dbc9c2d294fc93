"""Small test scenes built with bpy (kept tiny: CI has 2 cores)."""

from __future__ import annotations

import math

import bpy
import numpy as np

from photon_bake.blender import compat


def material(name, color=(0.8, 0.8, 0.8), emission=None, strength=0.0, shader="PRINCIPLED"):
    mat = bpy.data.materials.new(name)
    compat.ensure_nodes(mat)
    nt = mat.node_tree
    bsdf = nt.nodes.get("Principled BSDF")
    out = nt.nodes.get("Material Output")
    if shader == "DIFFUSE":
        nt.nodes.remove(bsdf)
        bsdf = nt.nodes.new("ShaderNodeBsdfDiffuse")
        bsdf.inputs["Color"].default_value = (*color, 1.0)
        nt.links.new(bsdf.outputs[0], out.inputs["Surface"])
    elif shader == "EMISSION":
        nt.nodes.remove(bsdf)
        bsdf = nt.nodes.new("ShaderNodeEmission")
        bsdf.inputs["Color"].default_value = (*(emission or color), 1.0)
        bsdf.inputs["Strength"].default_value = strength
        nt.links.new(bsdf.outputs[0], out.inputs["Surface"])
    else:
        bsdf.inputs["Base Color"].default_value = (*color, 1.0)
        bsdf.inputs["Roughness"].default_value = 1.0
        spec = bsdf.inputs.get("Specular IOR Level")
        if spec is not None:
            spec.default_value = 0.0
        if emission is not None:
            bsdf.inputs["Emission Color"].default_value = (*emission, 1.0)
            bsdf.inputs["Emission Strength"].default_value = strength
    return mat


def mesh_object(name, verts, faces, mat=None, location=(0, 0, 0), collection=None):
    me = bpy.data.meshes.new(name)
    me.from_pydata([tuple(map(float, v)) for v in verts], [], [tuple(f) for f in faces])
    me.update()
    ob = bpy.data.objects.new(name, me)
    ob.location = location
    (collection or bpy.context.scene.collection).objects.link(ob)
    if mat is not None:
        me.materials.append(mat)
    return ob


def plane(name, size=2.0, z=0.0, mat=None, flip=False, location=(0, 0, 0), subdiv=1):
    """An upward-facing square (downward when ``flip``) of ``subdiv``² quads split into triangles."""
    h = size / 2
    xs = np.linspace(-h, h, subdiv + 1)
    verts = [(x, y, z) for y in xs for x in xs]
    faces = []
    n = subdiv + 1
    for j in range(subdiv):
        for i in range(subdiv):
            a, b, c, d = j * n + i, j * n + i + 1, (j + 1) * n + i + 1, (j + 1) * n + i
            tri = [(a, b, c), (a, c, d)]
            faces += [t[::-1] for t in tri] if flip else tri
    return mesh_object(name, verts, faces, mat, location)


def box(name, size=1.0, mat=None, location=(0, 0, 0), inward=False):
    """A cube of triangles (outward normals, or inward for a room)."""
    h = size / 2
    v = [(-h, -h, -h), (h, -h, -h), (h, h, -h), (-h, h, -h), (-h, -h, h), (h, -h, h), (h, h, h), (-h, h, h)]
    quads = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    faces = []
    for a, b, c, d in quads:
        tri = [(a, b, c), (a, c, d)]
        faces += [t[::-1] for t in tri] if inward else tri
    return mesh_object(name, v, faces, mat, location)


def uv_sphere(name, radius=0.5, segments=12, rings=6, mat=None, location=(0, 0, 0)):
    """A smooth-shaded UV sphere: ``segments`` around, ``rings`` from pole to pole, quads between triangle fans
    at the poles, counter-clockwise seen from outside."""
    verts = [(0.0, 0.0, radius)]
    for i in range(1, rings):
        theta = math.pi * i / rings
        verts += [(radius * math.sin(theta) * math.cos(2 * math.pi * j / segments),
                   radius * math.sin(theta) * math.sin(2 * math.pi * j / segments), radius * math.cos(theta))
                  for j in range(segments)]
    verts.append((0.0, 0.0, -radius))
    ring = lambda i, j: 1 + (i - 1) * segments + j % segments  # noqa: E731
    bottom = len(verts) - 1
    faces = [(0, ring(1, j), ring(1, j + 1)) for j in range(segments)]
    faces += [(ring(i, j), ring(i + 1, j), ring(i + 1, j + 1), ring(i, j + 1))
              for i in range(1, rings - 1) for j in range(segments)]
    faces += [(ring(rings - 1, j), bottom, ring(rings - 1, j + 1)) for j in range(segments)]
    ob = mesh_object(name, verts, faces, mat, location)
    ob.data.shade_smooth()
    return ob


def lean_normals(ob, normal):
    """Give every corner of ``ob``'s mesh the custom normal ``normal`` (object space)."""
    me = ob.data
    me.normals_split_custom_set([tuple(map(float, normal))] * len(me.loops))
    me.update()
    return ob


def light(kind, energy, location=(0, 0, 2), rotation=(0, 0, 0), **fields):
    data = bpy.data.lights.new(f"{kind.lower()}_light", kind)
    data.energy = energy
    for k, val in fields.items():
        setattr(data, k, val)
    ob = bpy.data.objects.new(f"{kind.lower()}_light", data)
    ob.location = location
    ob.rotation_euler = rotation
    bpy.context.scene.collection.objects.link(ob)
    return ob


def simple_scene():
    """A grey floor and a red cube lit by a point light."""
    floor = plane("Floor", 4.0, mat=material("FloorMat", (0.7, 0.7, 0.7)))
    cube = box("Cube", 1.0, mat=material("CubeMat", (0.8, 0.2, 0.2)), location=(0, 0, 0.5))
    lamp = light("POINT", 200.0, location=(0.5, -0.5, 2.5))
    return floor, cube, lamp


def down():
    return (0.0, 0.0, 0.0)


def one_sided_emitter(name, emission, strength):
    """An emission material that emits from the front face only (Mix Shader by Geometry ▸ Backfacing), the
    engine's convention; Cycles' plain Emission shader emits from both sides."""
    mat = material(name, emission=emission, strength=strength, shader="EMISSION")
    nt = mat.node_tree
    em = [n for n in nt.nodes if n.type == 'EMISSION'][0]
    black = nt.nodes.new("ShaderNodeEmission")
    black.inputs["Strength"].default_value = 0.0
    geo = nt.nodes.new("ShaderNodeNewGeometry")
    mix = nt.nodes.new("ShaderNodeMixShader")
    nt.links.new(geo.outputs["Backfacing"], mix.inputs[0])
    nt.links.new(em.outputs[0], mix.inputs[1])
    nt.links.new(black.outputs[0], mix.inputs[2])
    nt.links.new(mix.outputs[0], nt.nodes["Material Output"].inputs["Surface"])
    return mat
