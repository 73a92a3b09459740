"""Datasets: a BVH reader (``bvh``), the CMU mocap in ``shared/data/cmu`` (``cmu``), and the
InterHuman / Inter-X loaders. Every loader returns motion in the project's convention: 22 SMPL-style
joints, metres, y-up, 30 fps, facing +Z (docs/ARCHITECTURE.md)."""
