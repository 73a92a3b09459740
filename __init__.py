"""InterCMDM Blender extension (the repository root is the extension).

Everything lives in `addon/` (bpy) and `intercmdm_core/` (torch, run in a worker process). This file
only re-exports the add-on's register/unregister; imports inside an extension must be relative.
"""
from .addon import register, unregister

__all__ = ["register", "unregister"]
