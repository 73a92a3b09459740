"""The ``intercmdm`` command line (``python -m intercmdm_core`` runs ``main.main``).

- ``main``: the command registry, ``main()`` and ``intercmdm generate``;
- ``bench``: ``intercmdm bench``, the streaming benchmark of the cached engine;
- ``demo``: ``intercmdm demo``, timeline -> motion -> Blender scene, preview render, npz and BVH.

The other sub-commands register themselves from their own modules (``train``, ``eval.commands``,
``data.cmu``) when ``main()`` runs. This ``__init__`` imports nothing.
"""
