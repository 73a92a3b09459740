"""InterCMDM core: block-causal latent diffusion for two-person interaction generation.

Importing the package itself imports nothing heavy. The modules that need torch import it;
`skeleton` and `bonemap` stay free of torch and numpy because the Blender add-on imports them inside
Blender, where torch is usually absent. Nothing here imports bpy at module level.
"""
__version__ = "0.1.0"
