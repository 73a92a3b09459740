"""Rotation helpers in numpy (float64-safe, vectorised over any leading dimensions).

Conventions:
- quaternions are ``[..., 4]`` as (w, x, y, z), unit length, active rotations: ``qrot(q, v)`` rotates
  ``v``; ``qmul(a, b)`` applies ``b`` first, then ``a`` (like matrices, ``A @ B``);
- rotation matrices are ``[..., 3, 3]`` acting on column vectors;
- 6D (Zhou et al. 2019) is the first two *columns* of the matrix, ``[..., 6]`` = (col0, col1), as
  HumanML3D/InterGen store it; it decodes by Gram-Schmidt.
Nothing here knows about the skeleton.
"""
from __future__ import annotations

import numpy as np

_EPS = 1e-12


def _as_float(x) -> np.ndarray:
    x = np.asarray(x)
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)


def normalize(v, axis: int = -1, eps: float = _EPS) -> np.ndarray:
    """``v / |v|`` along ``axis``; zero vectors stay zero."""
    v = _as_float(v)
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    return v / np.maximum(n, eps)


def qnormalize(q) -> np.ndarray:
    """Unit quaternion ``[..., 4]``."""
    return normalize(q)


def qmul(a, b) -> np.ndarray:
    """Hamilton product ``a * b`` of quaternions ``[..., 4]`` (broadcasting); applies ``b`` first."""
    a, b = _as_float(a), _as_float(b)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def qinv(q) -> np.ndarray:
    """Inverse of a unit quaternion (its conjugate)."""
    q = _as_float(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def qrot(q, v) -> np.ndarray:
    """Rotate vectors ``v [..., 3]`` by unit quaternions ``q [..., 4]`` (broadcasting)."""
    q, v = _as_float(q), _as_float(v)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def qbetween(u, v) -> np.ndarray:
    """The shortest-arc unit quaternion that turns direction ``u`` onto direction ``v``
    (``[..., 3]`` each, any length, broadcasting). For opposite directions it turns by 180 degrees
    about an axis perpendicular to ``u``; a zero vector gives the identity."""
    u, v = normalize(u), normalize(v)
    u, v = np.broadcast_arrays(u, v)
    w = 1.0 + np.sum(u * v, axis=-1, keepdims=True)
    axis = np.cross(u, v)
    q = np.concatenate([w, axis], axis=-1)
    # antiparallel: any axis perpendicular to u
    bad = (w[..., 0] < 1e-9) & (np.linalg.norm(u, axis=-1) > 0.5)
    if np.any(bad):
        ub = u[bad]
        trial = np.where(np.abs(ub[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        perp = normalize(np.cross(ub, trial))
        q[bad] = np.concatenate([np.zeros((len(ub), 1)), perp], axis=-1)
    zero = np.linalg.norm(q, axis=-1) < _EPS
    if np.any(zero):
        q[zero] = [1.0, 0.0, 0.0, 0.0]
    return normalize(q)


def quat_to_matrix(q) -> np.ndarray:
    """Unit quaternions ``[..., 4]`` (w, x, y, z) -> rotation matrices ``[..., 3, 3]``."""
    q = qnormalize(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    m = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=-1)
    return m.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(m) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` -> unit quaternions ``[..., 4]`` with w >= 0
    (Shepperd's method: numerically safe for every rotation)."""
    m = _as_float(m)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"m must have shape [..., 3, 3], got {m.shape}")
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # four candidate |components|, pick the largest for stability
    cand = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22,
                     1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1)
    k = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], _EPS)) * 2.0
    a = (m[..., 2, 1] - m[..., 1, 2]) / s
    b = (m[..., 0, 2] - m[..., 2, 0]) / s
    c = (m[..., 1, 0] - m[..., 0, 1]) / s
    d = (m[..., 0, 1] + m[..., 1, 0]) / s
    e = (m[..., 0, 2] + m[..., 2, 0]) / s
    f = (m[..., 1, 2] + m[..., 2, 1]) / s
    q = np.stack([
        np.select([k == 0, k == 1, k == 2], [s / 4, a, b], c),
        np.select([k == 0, k == 1, k == 2], [a, s / 4, d], e),
        np.select([k == 0, k == 1, k == 2], [b, d, s / 4], f),
        np.select([k == 0, k == 1, k == 2], [c, e, f], s / 4),
    ], axis=-1)
    q = q * np.where(q[..., :1] < 0, -1.0, 1.0)
    return qnormalize(q)


def matrix_to_rot6d(m) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` -> 6D ``[..., 6]`` = (first column, second column)."""
    m = _as_float(m)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"m must have shape [..., 3, 3], got {m.shape}")
    return np.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def rot6d_to_matrix(d6) -> np.ndarray:
    """6D ``[..., 6]`` -> rotation matrices ``[..., 3, 3]`` by Gram-Schmidt: column 0 = the first
    vector normalised, column 1 = the second made orthogonal to it and normalised, column 2 = their
    cross product. Accepts un-normalised network outputs."""
    d6 = _as_float(d6)
    if d6.shape[-1] != 6:
        raise ValueError(f"d6 must have shape [..., 6], got {d6.shape}")
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = normalize(a1)
    b2 = normalize(a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def rot_y(angle) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` about +y by ``angle`` radians (right-handed: +Z turns to
    +X for +90 degrees)."""
    a = _as_float(angle)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape(a.shape + (3, 3))


def quat_y(angle) -> np.ndarray:
    """Quaternions ``[..., 4]`` about +y by ``angle`` radians (same rotation as ``rot_y``)."""
    a = _as_float(angle) * 0.5
    z = np.zeros_like(a)
    return np.stack([np.cos(a), z, np.sin(a), z], axis=-1)


def yaw_of_direction(forward) -> np.ndarray:
    """Heading angle (radians) of direction(s) ``forward [..., 3]`` about +y, measured from +Z:
    ``rot_y(yaw_of_direction(f)) @ [0, 0, 1]`` points along ``f`` projected on the XZ plane."""
    f = _as_float(forward)
    return np.arctan2(f[..., 0], f[..., 2])


_AXIS = {"X": 0, "Y": 1, "Z": 2}


def euler_to_matrix(angles_deg, order: str) -> np.ndarray:
    """Euler angles in degrees ``[..., len(order)]`` -> rotation matrices ``[..., 3, 3]``.

    ``order`` is a string of axis letters such as ``"ZYX"``, in the order the BVH file lists the
    rotation channels; the result is ``R_order[0] @ R_order[1] @ ...`` (BVH's convention: the listed
    rotations are composed left to right, so the last one is applied to the vector first).
    """
    order = order.upper()
    a = np.deg2rad(_as_float(angles_deg))
    if a.shape[-1] != len(order) or any(ch not in _AXIS for ch in order):
        raise ValueError(f"order must name one of X/Y/Z per angle, got {order!r} for shape {a.shape}")
    out = np.broadcast_to(np.eye(3), a.shape[:-1] + (3, 3)).copy()
    for i, ch in enumerate(order):
        c, s = np.cos(a[..., i]), np.sin(a[..., i])
        r = np.zeros(a.shape[:-1] + (3, 3))
        k = _AXIS[ch]
        i1, i2 = (k + 1) % 3, (k + 2) % 3
        r[..., k, k] = 1.0
        r[..., i1, i1] = c
        r[..., i2, i2] = c
        r[..., i1, i2] = -s
        r[..., i2, i1] = s
        out = out @ r
    return out
