"""The bpy-free engine: unwrap, texel areas, direct light, photons, final gather, normalize, dilate.

Only numpy, embreex and xatlas are used here, so the engine runs in worker processes, under plain pytest and in
Blender's bundled Python alike. ``photon_bake.engine.bake`` is the entry point.
"""
