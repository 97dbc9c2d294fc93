"""The Photon Bake panel in Properties ▸ Render, and the per-object panel in Properties ▸ Object."""

from __future__ import annotations

import bpy

from . import compat
from .properties import PASSES, RAY_PASSES


def _stat(layout, label, value):
    row = layout.row()
    row.label(text=label)
    row.label(text=value)


GATHER_SETTINGS = ("gather", "direct_samples", "gather_samples", "denoiser", "denoise_strength", "stitch_seams")
"""The settings that only the Physical method reads: greyed out (inactive) for Paper."""


def _draw_settings(layout, context, owner, names):
    """Properties ``names`` of ``owner`` in Blender's split layout, greyed out while a bake runs; the
    ``GATHER_SETTINGS`` among them are also greyed out while the method is Paper, which ignores them."""
    layout.use_property_split = True
    layout.use_property_decorate = False
    col = layout.column()
    col.enabled = not context.window_manager.photon_bake_running
    paper = context.scene.photon_bake.method == 'PAPER'
    for name in names:
        if name in GATHER_SETTINGS:
            row = col.row()
            row.active = not paper
            row.prop(owner, name)
        else:
            col.prop(owner, name)


def draw_controls(layout, context):
    """Bake / Cancel / Clear, the progress bar and the status line."""
    wm = context.window_manager
    row = layout.row(align=True)
    row.scale_y = 1.4
    if wm.photon_bake_running:
        row.operator("photon_bake.cancel", icon='CANCEL')
    else:
        row.operator("photon_bake.bake", icon='RENDER_STILL')
        row.operator("photon_bake.refine", icon='SHADERFX', text="Refine")
        row.operator("photon_bake.clear", icon='TRASH', text="Clear")
    if wm.photon_bake_running or wm.photon_bake_status:
        if compat.has_layout_progress(bpy) and wm.photon_bake_running:
            layout.progress(factor=wm.photon_bake_progress, type='BAR',
                            text=f"{wm.photon_bake_progress * 100:.0f}%  {wm.photon_bake_status}")
        else:
            layout.label(text=wm.photon_bake_status)


class PHOTONBAKE_PT_panel(bpy.types.Panel):
    bl_label = "Photon Bake"
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "render"

    def draw(self, context):
        draw_controls(self.layout, context)
        _draw_settings(self.layout, context, context.scene.photon_bake,
                       ("photons", "method", "gather", "direct_samples", "gather_samples", "denoiser",
                        "denoise_strength", "stitch_seams", "lit_side", "max_bounces", "survival", "seed",
                        "workers", "scheduler"))
        s = context.scene.photon_bake
        if s.denoiser == 'OIDN':
            from ..engine.post.oidn import oidn_available
            if not oidn_available():
                box = self.layout.box()
                box.label(text="OIDN needs the pyoidn module:", icon='ERROR')
                box.label(text="run Blender's Python with -m pip install pyoidn, then restart Blender")


class PHOTONBAKE_PT_lightmaps(bpy.types.Panel):
    bl_label = "Lightmaps"
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "render"
    bl_parent_id = "PHOTONBAKE_PT_panel"

    def draw(self, context):
        _draw_settings(self.layout, context, context.scene.photon_bake,
                       ("selection", "unwrap", "uv_layer", "texels_per_unit", "max_resolution", "padding",
                        "output_dir", "apply_materials"))


class PHOTONBAKE_PT_stats(bpy.types.Panel):
    bl_label = "Last Bake"
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "render"
    bl_parent_id = "PHOTONBAKE_PT_panel"
    bl_options = {'DEFAULT_CLOSED'}

    def draw(self, context):
        layout = self.layout
        s = context.scene.photon_bake
        if not s.has_stats:
            layout.label(text="No bake yet")
            return
        col = layout.column(align=True)
        if s.last_message:
            col.label(text=s.last_message)
        _stat(col, "Objects", f"{s.stat_objects}")
        _stat(col, "Photons", f"{s.stat_photons:,.0f}")
        _stat(col, "Ray segments", f"{s.stat_ray_segments:,.0f}")
        _stat(col, "Photons / s", f"{s.stat_photons_per_second:,.0f}")
        _stat(col, "Texels", f"{s.stat_texels:,.0f}")
        _stat(col, "Workers", f"{s.stat_workers}")
        _stat(col, "Noise (before denoising)", f"{s.stat_noise * 100:.1f} %")
        _stat(col, "Baked from behind", f"{s.stat_flipped_m2:,.2f} m²")
        for name, label in PASSES.items():
            value = f"{getattr(s, f'stat_seconds_{name}'):.2f}"
            if name in RAY_PASSES:
                value += f"  ({getattr(s, f'stat_rays_{name}'):,.0f} rays)"
            _stat(col, f"{label} s", value)
        _stat(col, "Assign s", f"{s.stat_seconds_assign:.2f}")
        _stat(col, "Total s", f"{s.stat_seconds_total:.2f}")
        if s.stat_capped:
            col.separator()
            col.label(text="Capped by Max Resolution:", icon='ERROR')
            for line in s.stat_capped.splitlines():
                name, density = line.split("\t")
                _stat(col, f"  {name}", f"{density} texels/m")


class PHOTONBAKE_PT_object(bpy.types.Panel):
    bl_label = "Photon Bake"
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "object"

    @classmethod
    def poll(cls, context):
        return context.object is not None and context.object.type == 'MESH'

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        pb = context.object.photon_bake
        layout.prop(pb, "include")
        col = layout.column()
        col.enabled = pb.include
        col.prop(pb, "resolution")
        col.prop(pb, "image")


class PHOTONBAKE_PT_view3d(bpy.types.Panel):
    """The same controls in the 3D View sidebar (N ▸ Photon Bake), for baking while looking at the scene."""

    bl_label = "Photon Bake"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Photon Bake"

    def draw(self, context):
        layout = self.layout
        s = context.scene.photon_bake
        draw_controls(layout, context)
        _draw_settings(layout, context, s, ("photons", "method", "gather", "texels_per_unit", "output_dir"))
        if s.has_stats and s.last_message:
            layout.label(text=s.last_message)
        ob = context.object
        if ob is not None and ob.type == 'MESH':
            box = layout.box()
            box.label(text=ob.name, icon='OBJECT_DATA')
            box.prop(ob.photon_bake, "include")
            box.prop(ob.photon_bake, "resolution")


classes = (PHOTONBAKE_PT_panel, PHOTONBAKE_PT_lightmaps, PHOTONBAKE_PT_stats, PHOTONBAKE_PT_object,
           PHOTONBAKE_PT_view3d)
