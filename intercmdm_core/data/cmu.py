"""The CMU motion capture kept in ``shared/data/cmu`` (see its ``SOURCES.md``).

- ``pairs/`` + ``PAIRS.tsv``: real two-person takes (CMU 31-joint BVH, 30 fps). Both files of a pair
  share one world frame, so a pair is canonicalised *together* (``features.canonicalize_pair``).
- ``single/`` + ``CLIPS.tsv``: one-person clips (CC_Base BVH, 60 fps, cm), canonicalised alone.
- ``independent_pairs``: two unrelated single clips side by side. They are honest training pairs for
  the *independent* mask only, and carry ``mask="independent"`` so the sampler uses them only there.

Records are dicts::

    name      str
    caption   str        the CMU description (pairs, singles) or "one person <a>; the other person <b>"
    joints    float32    [2, T, 22, 3] (pairs) or [T, 22, 3] (singles); metres, y-up, 30 fps, canonical
    features  float32    [2, T-1, 262] or [T-1, 262] (``features.encode``)
    mask      None | "independent"   None: usable under every mask
    kind      "pair" | "single" | "independent"
    files     list of BVH file names; fps (30) and frames (T)

A broken or unreadable file is reported (``warnings.warn``, and in ``data_check``) and skipped; it is
never fatal.
"""
from __future__ import annotations

import csv
import warnings
from pathlib import Path

import numpy as np

from ..features import canonicalize_pair, canonicalize_single, encode
from ..rotations import rot_y
from .bvh import FPS, load_bvh_joints


def _cmu_root(root) -> Path:
    """Accept ``.../cmu`` or its parent (``.../data``)."""
    r = Path(root)
    if (r / "cmu").is_dir() and not (r / "pairs").is_dir() and not (r / "single").is_dir():
        r = r / "cmu"
    if not r.is_dir():
        raise ValueError(f"root {str(r)!r} is not a directory (expected shared/data/cmu)")
    return r


def _read_tsv(path: Path, required: tuple) -> list:
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh, delimiter="\t"))
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror or e})") from None
    if rows:
        missing = [c for c in required if c not in rows[0]]
        if missing:
            raise ValueError(f"{path}: missing column(s) {', '.join(missing)}")
    return rows


def _f32(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float32)


def _load_pairs(root: Path, with_features: bool = True):
    rows = _read_tsv(root / "pairs" / "PAIRS.tsv", ("description", "file_A", "file_B"))
    records, rejected = [], []
    for row in rows:
        fa, fb = row["file_A"], row["file_B"]
        try:
            ja, ia = load_bvh_joints(root / "pairs" / fa, target_fps=FPS)
        except ValueError as e:
            rejected.append({"file": fa, "reason": str(e)})
            continue
        try:
            jb, ib = load_bvh_joints(root / "pairs" / fb, target_fps=FPS)
        except ValueError as e:
            rejected.append({"file": fb, "reason": str(e)})
            continue
        T = min(len(ja), len(jb))
        if T < 2:
            rejected.append({"file": f"{fa}+{fb}", "reason": f"only {T} common frame(s)"})
            continue
        j1, j2, _ = canonicalize_pair(ja[:T], jb[:T])
        joints = np.stack([j1, j2])
        rec = {
            "name": f"{Path(fa).stem.replace('_30fps', '')}+{Path(fb).stem.replace('_30fps', '')}",
            "caption": row["description"].strip(),
            "joints": _f32(joints),
            "mask": None,
            "kind": "pair",
            "files": [fa, fb],
            "fps": FPS,
            "frames": T,
            "info": [ia, ib],
        }
        if with_features:
            rec["features"] = _f32(encode(joints))
        records.append(rec)
    return records, rejected


def _load_singles(root: Path, with_features: bool = True):
    rows = _read_tsv(root / "single" / "CLIPS.tsv", ("file", "description"))
    records, rejected = [], []
    listed = set()
    for row in rows:
        f = row["file"]
        listed.add(f)
        try:
            j, info = load_bvh_joints(root / "single" / f, target_fps=FPS)
            jc, _ = canonicalize_single(j)
        except ValueError as e:
            rejected.append({"file": f, "reason": str(e)})
            continue
        rec = {
            "name": Path(f).stem,
            "caption": row["description"].strip(),
            "joints": _f32(jc),
            "mask": None,
            "kind": "single",
            "files": [f],
            "fps": FPS,
            "frames": int(len(jc)),
            "subject": row.get("subject"),
            "trial": row.get("trial"),
            "info": info,
        }
        if with_features:
            rec["features"] = _f32(encode(jc))
        records.append(rec)
    for p in sorted((root / "single").glob("*.bvh")):
        if p.name not in listed:
            rejected.append({"file": p.name, "reason": "not listed in CLIPS.tsv (no caption)"})
    return records, rejected


def _warn(rejected: list):
    for r in rejected:
        warnings.warn(f"skipped {r['file']}: {r['reason']}", stacklevel=3)


def load_cmu_pairs(root, with_features: bool = True) -> list:
    """The real two-person takes listed in ``<root>/pairs/PAIRS.tsv`` (``root`` = ``shared/data/cmu``
    or ``shared/data``). Each record's ``joints`` is ``[2, T, 22, 3]``, file_A first, both people in
    the pair's canonical frame; ``features`` ``[2, T-1, 262]``."""
    records, rejected = _load_pairs(_cmu_root(root), with_features)
    _warn(rejected)
    return records


def load_cmu_singles(root, with_features: bool = True) -> list:
    """The one-person clips listed in ``<root>/single/CLIPS.tsv``: ``joints`` ``[T, 22, 3]``
    canonical (own floor, facing +Z at frame 0), ``features`` ``[T-1, 262]``."""
    records, rejected = _load_singles(_cmu_root(root), with_features)
    _warn(rejected)
    return records


GLITCH_STEP_M = 0.3     # a joint moving more than this in one 30 fps frame (9 m/s) is suspect


def _summary(records: list, rejected: list, people: int) -> dict:
    frames = int(sum(r["frames"] for r in records))
    steps, suspect = [], []
    for r in records:
        if r["frames"] < 2:
            continue
        step = np.linalg.norm(np.diff(r["joints"], axis=-3), axis=-1)     # [..., T-1, 22]
        per_frame = step.reshape(-1, step.shape[-2], step.shape[-1]).max(axis=(0, 2))
        steps.append(float(per_frame.max()))
        n_over = int((per_frame > GLITCH_STEP_M).sum())
        if n_over:
            suspect.append({"name": r["name"], "max_joint_step_m": round(float(per_frame.max()), 3),
                            "frames_over": n_over})
    return {
        "sequences": len(records),
        "people": people * len(records),
        "frames": frames,
        "minutes": round(frames / FPS / 60.0, 3),
        "fps": FPS,
        "max_joint_step_m": round(max(steps), 3) if steps else 0.0,
        "suspect": suspect,
        "rejected": rejected,
    }


def data_check(root) -> dict:
    """Load everything under ``root`` (``shared/data/cmu``) and report, per dataset (``pairs``,
    ``singles``): sequence count, people, frames at 30 fps, total minutes, the largest per-frame
    joint step (m), the ``suspect`` sequences whose joints jump more than ``GLITCH_STEP_M`` in a
    frame (kept: real data has glitches) and the rejected files ``[{"file", "reason"}]``. A broken
    file or a missing list is reported, never raised."""
    r = _cmu_root(root)
    out = {"root": str(r)}
    for key, loader, people in (("pairs", _load_pairs, 2), ("singles", _load_singles, 1)):
        try:
            records, rejected = loader(r, with_features=True)
        except ValueError as e:
            records, rejected = [], [{"file": key, "reason": str(e)}]
        out[key] = _summary(records, rejected, people)
    return out


def independent_pairs(singles: list, rng, n: int, *, offset: float = 1.5, random_yaw: bool = False,
                      max_frames: int | None = None) -> list:
    """``n`` pairs made of two different, unrelated single clips, for the *independent* mask only.

    Each person is a random crop of common length ``T = min(len_a, len_b, max_frames)``,
    re-canonicalised (floor 0, root at XZ = 0, facing +Z at frame 0). Person 2 is then turned about
    +y by a random yaw (``random_yaw``; otherwise it also faces +Z) and moved ``offset`` metres along
    +X or -X (random side). Records as the module docstring, ``mask="independent"``, caption
    ``"one person <a>; the other person <b>"``. ``rng``: a ``numpy.random.Generator`` or a seed.
    """
    if len(singles) < 2:
        raise ValueError(f"singles must hold at least 2 clips, got {len(singles)}")
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if max_frames is not None and max_frames < 2:
        raise ValueError(f"max_frames must be >= 2, got {max_frames}")
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    out = []
    for _ in range(n):
        a, b = rng.choice(len(singles), size=2, replace=False)
        sa, sb = singles[int(a)], singles[int(b)]
        T = min(len(sa["joints"]), len(sb["joints"]))
        if max_frames is not None:
            T = min(T, int(max_frames))
        crops = []
        for s in (sa, sb):
            start = int(rng.integers(0, len(s["joints"]) - T + 1))
            jc, _ = canonicalize_single(np.asarray(s["joints"][start:start + T], dtype=np.float64))
            crops.append(jc)
        yaw = float(rng.uniform(-np.pi, np.pi)) if random_yaw else 0.0
        side = 1.0 if rng.random() < 0.5 else -1.0
        j2 = crops[1] @ rot_y(yaw).T + np.array([side * offset, 0.0, 0.0])
        joints = np.stack([crops[0], j2])
        out.append({
            "name": f"indep:{sa['name']}+{sb['name']}",
            "caption": f"one person {sa['caption']}; the other person {sb['caption']}",
            "joints": _f32(joints),
            "features": _f32(encode(joints)),
            "mask": "independent",
            "kind": "independent",
            "files": list(sa.get("files", [])) + list(sb.get("files", [])),
            "fps": FPS,
            "frames": T,
        })
    return out


if __name__ == "__main__":          # python -m intercmdm_core.data.cmu ../shared/data/cmu
    import json
    import sys

    if len(sys.argv) != 2:
        sys.exit("usage: python -m intercmdm_core.data.cmu <shared/data/cmu>")
    print(json.dumps(data_check(sys.argv[1]), indent=2))
