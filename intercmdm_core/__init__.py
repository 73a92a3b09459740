"""InterCMDM core: block-causal latent diffusion for two-person interaction generation.

Importing this package imports torch. Nothing here imports bpy.
"""
__version__ = "0.1.0"
