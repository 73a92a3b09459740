"""InterCMDM core: block-causal latent diffusion for two-person interaction generation.

Importing the package itself imports nothing heavy. The modules that need torch import it;
`motion/` is numpy only (and `motion.skeleton` and `motion.bonemap` are free of numpy too) because the
Blender add-on imports it inside Blender, where torch is usually absent. Nothing here imports bpy at
module level.

Layout (one folder per box of the paper, see docs/DESIGN.md): `config` (ground floor), `motion/`
(skeleton, rotations, features, bone maps, clean-up), `model/` (the networks), `data/` (datasets),
`checkpoint`, `timeline`, `sampling/` (how latents are made), `pipeline` (checkpoint + timeline ->
motion), `eval/` (metrics and the eval commands), `train`, `worker`, `cli/` (the `intercmdm` command).
"""
__version__ = "0.1.0"
