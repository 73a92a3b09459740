"""Motion math without torch: the Blender add-on imports these modules inside Blender.

- ``skeleton``: the 22-joint SMPL-style skeleton (plain tuples: loads without numpy or torch);
- ``bonemap``: bone maps, which bone of a rig plays each of the 22 joints (JSON presets; no numpy);
- ``rotations``: quaternion, matrix, Euler and 6D rotation helpers (numpy);
- ``features``: the 262-d InterHuman per-person features, canonicalisation, encode / decode (numpy);
- ``bodies``: body capsules per limb (documented radii) and segment-segment distances (numpy);
- ``cleanup``: the physical clean-up pass (rigid bones, planted feet, floor, no body inside the other).

This ``__init__`` imports nothing, so ``from intercmdm_core.motion import skeleton`` stays as light as
the module itself.
"""
