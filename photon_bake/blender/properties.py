"""Settings of the bake (``Scene.photon_bake``), per object (``Object.photon_bake``) and the progress of a running
bake (``WindowManager.photon_bake_*``, not saved).

This is the scripting API documented in the README ("Options")::

    s = bpy.context.scene.photon_bake
    s.photons = 1_000_000; s.method = 'PHYSICAL'
    bpy.context.object.photon_bake.resolution = 256
    bpy.ops.photon_bake.bake()
    img = bpy.context.object.photon_bake.image     # RGB = E/π (PHYSICAL), linear
"""

from __future__ import annotations

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from . import compat

METHODS = [
    ("PHYSICAL", "Physical", "Lightmap in physical units: RGB = irradiance / π, so shown radiance = albedo × map"),
    ("PAPER", "Paper", "Bigler, Shirley and Parker's normalisation: the map is scaled by its brightest texel"),
]
UNWRAPS = [
    ("XATLAS", "xatlas", "Generate lightmap UVs with xatlas and write them to the UV map named below"),
    ("EXISTING", "Existing UV map", "Bake into each mesh's existing UV map named below (your own lightmap UVs)"),
]
SELECTIONS = [
    ("ALL", "All Visible", "Bake every mesh object that renders (objects can opt out under Object ▸ Photon Bake)"),
    ("SELECTED", "Selected", "Bake only the selected mesh objects; the others still cast shadows and reflect"),
]
GATHERS = [
    ("FULL", "Direct + Final Gather",
     "Per texel: direct light with shadow rays, and one final-gather bounce over the photons' indirect light"),
    ("DIRECT", "Direct Only", "Per texel: direct light with shadow rays; the indirect light is the photon histogram"),
    ("NONE", "None", "The pure photon histogram, direct light included (noisy: needs many photons per texel)"),
]
"""Values of ``gather``, the engine's ``GATHER_MODES``; Physical only (Paper is always the pure histogram)."""
DENOISERS = [
    ("NLM", "Built-in (NLM)",
     "Variance-aware non-local means guided by each texel's chart, position and normal: keeps shadow edges, "
     "never mixes charts, keeps every chart's light"),
    ("OIDN", "Open Image Denoise",
     "OIDN's lightmap filter; needs the pyoidn module installed into Blender's Python (not bundled)"),
    ("NONE", "None", "Keep the raw, noisy maps"),
]
"""Values of ``denoiser``, the engine's ``DENOISERS``."""

LIT_SIDES = [
    ("AUTO", "Auto",
     "Bake the side of each face the light reaches: a region whose front gets almost no light while its back is "
     "lit is baked from its back, as a render that shades both sides shows it"),
    ("FRONT", "Front", "Bake the side each face's normal points to, as Cycles' bake does"),
]
"""Values of ``lit_side``, the engine's ``LIT_SIDES``."""
SURVIVALS = [
    ("AUTO", "Method Default", "Max for Physical; the mean of RGB for Paper, as the paper does"),
    ("MAX", "Max Albedo", "Russian roulette with the largest RGB albedo component"),
    ("MEAN", "Mean Albedo", "Russian roulette with the mean RGB albedo"),
]


class PhotonBakeSlotRecord(bpy.types.PropertyGroup):
    """What a bake changed in one material slot of an object, so that ``photon_bake.clear`` can undo it."""

    index: IntProperty()
    link: StringProperty()  # the slot's original link ('OBJECT' or 'DATA')
    object_material: PointerProperty(type=bpy.types.Material)  # the object-level material before the bake
    original: PointerProperty(type=bpy.types.Material)  # the material that was shown (read back by re-bakes)
    lightmap_material: PointerProperty(type=bpy.types.Material)  # the per-object copy the bake added


class PhotonBakeObjectSettings(bpy.types.PropertyGroup):
    include: BoolProperty(
        name="Bake Lightmap",
        description="Give this object a lightmap; an excluded object still occludes, reflects and emits",
        default=True,
    )
    resolution: IntProperty(
        name="Resolution",
        description="Lightmap size in texels (square); 0 derives it from the scene's texels per metre",
        default=0, min=0, soft_max=4096, max=16384,
    )
    image: PointerProperty(
        name="Lightmap",
        description="The baked lightmap image of this object (PHYSICAL: RGB = irradiance / π, linear)",
        type=bpy.types.Image,
    )
    # Bookkeeping of the last bake, used by photon_bake.clear (not meant for users).
    baked: BoolProperty(default=False, options={'HIDDEN'})
    uv_layer: StringProperty(options={'HIDDEN'})  # the UV map the bake added ('' when it existed already)
    added_slots_from: IntProperty(default=-1, options={'HIDDEN'})  # mesh slot count before slots were added
    slots: CollectionProperty(type=PhotonBakeSlotRecord, options={'HIDDEN'})
    # the mesh as it was before the bake triangulated n-gons that xatlas split (restored by photon_bake.clear)
    mesh_backup: PointerProperty(type=bpy.types.Mesh, options={'HIDDEN'})
    # the object's own mesh while it shows a baked copy of its evaluated mesh, and the modifiers turned off
    # meanwhile as "name<TAB>show_viewport<TAB>show_render" lines (both restored by photon_bake.clear)
    original_mesh: PointerProperty(type=bpy.types.Mesh, options={'HIDDEN'})
    disabled_modifiers: StringProperty(options={'HIDDEN'})
    # the EXR file the last bake wrote for this object, kept by Clear as the file is: a later bake of this object
    # may overwrite that file, never one it did not write
    lightmap_file: StringProperty(options={'HIDDEN'})  # as the image's path: '//' = next to the .blend
    # the raw bake beside that file, which Refine reads (removed by Clear), and a hash of the object's geometry
    # and transform when it was baked: a Refine after they changed asks for a bake
    raw_file: StringProperty(options={'HIDDEN'})
    raw_key: StringProperty(options={'HIDDEN'})


class PhotonBakeSceneSettings(bpy.types.PropertyGroup):
    photons: IntProperty(
        name="Photons", description="Total number of photons emitted from all lights",
        default=8_000_000, min=1, soft_min=1000, soft_max=100_000_000,
    )
    seed: IntProperty(name="Seed", description="Random seed (same seed and settings give the same bake)",
                      default=0, min=0)
    workers: IntProperty(name="Workers", description="Worker processes; 0 uses all CPU cores",
                         default=0, min=0, soft_max=64)
    scheduler: StringProperty(
        name="Scheduler",
        description="Where the work runs: empty for this computer's workers, local:N for a Dask cluster of N "
                    "workers here, or a running Dask scheduler's address (tcp://host:8786, tls://host:8786)",
        default="",
    )
    texels_per_unit: FloatProperty(
        name="Texels per Metre", description="Lightmap texel density used when an object's resolution is 0",
        default=20.0, min=0.01, soft_max=1000.0,
    )
    max_resolution: IntProperty(name="Max Resolution", description="Largest derived lightmap size in texels",
                                default=1024, min=4, max=16384)
    method: EnumProperty(name="Method", items=METHODS, default="PHYSICAL")
    gather: EnumProperty(name="Gather", items=GATHERS, default="FULL",
                         description="What each texel gathers itself instead of reading from the photons "
                                     "(Physical only)")
    direct_samples: IntProperty(
        name="Direct Samples",
        description="Light samples per texel and their shadow rays, four from each surface point where every "
                    "light has extent, else one (Physical only)",
        default=32, min=1, soft_max=256,
    )
    gather_samples: IntProperty(
        name="Gather Samples",
        description="Final-gather rays per texel, eight from each surface point (Physical, Direct + Final Gather)",
        default=128, min=1, soft_max=1024,
    )
    denoiser: EnumProperty(name="Denoiser", items=DENOISERS, default="NLM",
                           description="How the maps are denoised (Physical only); Refine re-runs it on the last "
                                       "bake without tracing")
    denoise_strength: FloatProperty(
        name="Denoise Strength", description="Scales the denoiser's filter: 0 is off, 1 the default, more "
                                             "smooths more (NLM)",
        default=1.0, min=0.0, soft_max=4.0,
    )
    stitch_seams: BoolProperty(
        name="Stitch Seams", description="Make the lightmap agree on both sides of every UV seam of a smooth "
                                         "surface (least squares; keeps each chart's light)",
        default=True,
    )
    lit_side: EnumProperty(name="Lit Side", items=LIT_SIDES, default="AUTO",
                           description="Which side of each face is baked")
    max_bounces: IntProperty(name="Max Bounces", description="Longest photon path (diffuse bounces)",
                             default=64, min=0, soft_max=256)
    survival: EnumProperty(name="Survival", items=SURVIVALS, default="AUTO")
    padding: IntProperty(name="Padding", description="Texels to dilate the lightmap into beyond the UV charts",
                         default=2, min=0, max=64)
    uv_layer: StringProperty(name="UV Map", description="Name of the lightmap UV map", default="PhotonBake")
    unwrap: EnumProperty(name="Unwrap", items=UNWRAPS, default="XATLAS")
    selection: EnumProperty(name="Objects", items=SELECTIONS, default="ALL")
    output_dir: StringProperty(
        name="Output Folder",
        description="Folder for the OpenEXR lightmaps ('//' = next to the .blend; packed into an unsaved file)",
        default="//lightmaps/", subtype='DIR_PATH', **compat.blend_relative_path_options(),
    )
    apply_materials: BoolProperty(
        name="Show in Materials",
        description="Wire the lightmaps into per-object copies of the materials (albedo × lightmap)",
        default=True,
    )

    # Statistics of the last bake (read-only in the UI).
    has_stats: BoolProperty(default=False)
    stat_photons: FloatProperty(name="Photons", precision=0)
    stat_ray_segments: FloatProperty(name="Ray Segments", precision=0)
    stat_photons_per_second: FloatProperty(name="Photons/s", precision=0)
    stat_texels: FloatProperty(name="Texels", precision=0)
    stat_workers: IntProperty(name="Workers")
    stat_objects: IntProperty(name="Objects")
    stat_seconds_total: FloatProperty(name="Total s")
    stat_seconds_unwrap: FloatProperty(name="Unwrap s", description="xatlas charts and exact texel areas")
    stat_seconds_sides: FloatProperty(name="Lit Sides s",
                                      description="The photons that decide which faces are baked from behind")
    stat_seconds_trace: FloatProperty(name="Trace s", description="The direct light, photon and final gather passes")
    stat_seconds_direct: FloatProperty(name="Direct Light s")
    stat_seconds_photons: FloatProperty(name="Photons s")
    stat_seconds_final: FloatProperty(name="Final Gather s")
    stat_seconds_normalize: FloatProperty(name="Normalize s")
    stat_seconds_post: FloatProperty(name="Denoise + Seams s",
                                     description="The post-passes: denoise, dilate and stitch every map")
    stat_seconds_denoise: FloatProperty(name="Denoise CPU s")
    stat_seconds_dilate: FloatProperty(name="Dilate CPU s")
    stat_seconds_stitch: FloatProperty(name="Stitch CPU s")
    stat_noise: FloatProperty(name="Noise", subtype='FACTOR',
                              description="The median relative standard error of the baked texels before "
                                          "denoising")
    stat_flipped_m2: FloatProperty(name="Baked from Behind", unit='AREA',
                                   description="The surface baked on its back, the side the light reaches (Lit "
                                               "Side: Auto)")
    stat_capped: StringProperty(name="Capped by Max Resolution",
                                description="The objects whose texel density Max Resolution capped, one per line: "
                                            "name, then texels per metre")
    stat_seconds_assign: FloatProperty(name="Assign s")
    stat_rays_direct: FloatProperty(name="Shadow Rays", precision=0)
    stat_rays_final: FloatProperty(name="Gather Rays", precision=0)
    last_message: StringProperty(name="Last Bake")


PASSES = {
    "unwrap": "Unwrap",
    "sides": "Lit sides",
    "direct": "Direct light",
    "photons": "Photons",
    "final": "Final gather",
    "normalize": "Normalize",
    "post": "Denoise + seams",
}
"""The engine's passes (``BakeStats.seconds``) with their labels under Last Bake: ``stat_seconds_<pass>`` each."""

POST_PASSES = ("denoise", "dilate", "stitch")
"""The post-passes whose CPU seconds the workers report (``BakeStats.post_seconds``): ``stat_seconds_<pass>``."""

TRACE_PASSES = ("sides", "direct", "photons", "final")
"""The passes ``stat_seconds_trace`` adds up: the light transport."""

RAY_PASSES = ("direct", "final")
"""The gathering passes whose rays are counted (``BakeStats.rays``): ``stat_rays_<pass>`` each."""


def bake_settings(props: PhotonBakeSceneSettings):
    """The engine's ``BakeSettings`` from the scene's settings: the same names, one for one."""
    from ..engine.settings import BakeSettings

    return BakeSettings(photons=int(props.photons), seed=int(props.seed), workers=int(props.workers),
                        texels_per_unit=float(props.texels_per_unit), max_resolution=int(props.max_resolution),
                        method=props.method, max_bounces=int(props.max_bounces), survival=props.survival,
                        padding=int(props.padding), gather=props.gather, direct_samples=int(props.direct_samples),
                        gather_samples=int(props.gather_samples), denoiser=props.denoiser,
                        denoise_strength=float(props.denoise_strength), stitch_seams=bool(props.stitch_seams),
                        lit_side=props.lit_side, scheduler=props.scheduler.strip())

classes = (PhotonBakeSlotRecord, PhotonBakeObjectSettings, PhotonBakeSceneSettings)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.photon_bake = PointerProperty(type=PhotonBakeSceneSettings)
    bpy.types.Object.photon_bake = PointerProperty(type=PhotonBakeObjectSettings)
    wm = bpy.types.WindowManager
    wm.photon_bake_progress = FloatProperty(name="Progress", min=0.0, max=1.0, subtype='FACTOR',
                                            options={'SKIP_SAVE'})
    wm.photon_bake_status = StringProperty(name="Status", options={'SKIP_SAVE'})
    wm.photon_bake_running = BoolProperty(name="Running", options={'SKIP_SAVE'})


def unregister():
    wm = bpy.types.WindowManager
    for name in ("photon_bake_running", "photon_bake_status", "photon_bake_progress"):
        if hasattr(wm, name):
            delattr(wm, name)
    del bpy.types.Object.photon_bake
    del bpy.types.Scene.photon_bake
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
