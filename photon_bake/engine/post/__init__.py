"""The post-processing passes on each object's gathered map, in the order the bake runs them:
denoise (``denoise``, optionally ``oidn``) → dilate (``..dilate``) → stitch (``stitch``). ``flux`` keeps each
chart's light through all of them. They read only numpy arrays of one object, so they run in the workers and
again on a kept raw bake (Refine)."""
