"""The CMU motion capture kept in ``shared/data/cmu`` (see its ``SOURCES.md``).

- ``pairs/`` + ``PAIRS.tsv``: real two-person takes (CMU 31-joint BVH, 30 fps). Both files of a pair
  share one world frame, so a pair is canonicalised *together* (``features.canonicalize_pair``).
- ``single/`` + ``CLIPS.tsv``: one-person clips (CC_Base BVH, 60 fps, cm), canonicalised alone.
- ``salsa/`` + ``PAIRS.tsv``: a couple dancing salsa (Daz-friendly 43-joint BVH, 120 fps); the lead
  (subject 60) is person 1, the follow (61) person 2, and the record says ``leader=1``.
- ``single_more/`` and ``single_mp/`` (+ ``CLIPS.tsv``): more one-person clips (Daz-friendly,
  3dsMax-friendly and MotionBuilder-friendly BVH, 120 fps), loaded like ``single/``.
- ``independent_pairs``: two unrelated single clips side by side. They are honest training pairs for
  the *independent* mask only, and carry ``mask="independent"`` so the sampler uses them only there.
- ``side_walk_pairs``: two straight single walks of about the same speed, set side by side and walking
  the same way, captioned as the CMU synchronized walk (``train.side_walk_pairs``; off by default).

Every file is read with its skeleton auto-detected among the bone-map presets, the converter's
T-pose frame dropped where the preset says so (or where it is detected), and resampled to 30 fps.

Records are dicts::

    name      str
    caption   str        the CMU description (pairs, singles) or "one person <a>; the other person <b>"
    captions  list[str]  every phrasing of the shared caption (``caption`` is the first)
    captions1, captions2 list[str] | None   person 1's / person 2's own captions (pairs; None: use the
                         shared one): the A/B split of a CMU description, lead / follow, or each clip's
                         own description in an independent pair
    leader    None | 1   salsa: person 1 leads (kept as person 1 under the leader-follower mask)
    group     str        "pairs", "salsa", "single", "single_more", "single_mp" or "independent"
    joints    float32    [2, T, 22, 3] (pairs) or [T, 22, 3] (singles); metres, y-up, 30 fps, canonical
    features  float32    [2, T-1, 262] or [T-1, 262] (``features.encode``)
    mask      None | "independent"   None: usable under every mask
    kind      "pair" | "single" | "independent" | "composed"
    files     list of BVH file names; fps (30) and frames (T)

A broken or unreadable file is reported (``warnings.warn``, and in ``data_check``) and skipped; it is
never fatal.
"""
from __future__ import annotations

import csv
import warnings
from pathlib import Path

import numpy as np

from ..eval.captions import person_stats
from ..motion.features import canonicalize_pair, canonicalize_single, encode
from ..motion.rotations import rot_y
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


# Phrasings of the CMU pair descriptions (the first one of each is the description itself), and each
# person's own caption: the A/B split where the description names A and B, and where both people do the
# same thing (the handshake, the synchronized walk, the squats) what each one does, the same phrasings
# for both. Keys: the PAIRS.tsv description.
PAIR_CAPTIONS = {
    "walk, shake hands": (
        ["walk, shake hands", "two people walk up to each other and shake hands",
         "a handshake greeting", "two people greet each other with a handshake"],
        ["a person walks up to the other and shakes hands", "a person greets the other with a handshake"],
        ["a person walks up to the other and shakes hands", "a person greets the other with a handshake"]),
    "synchronized walk": (
        ["synchronized walk", "two people walk side by side", "two people walk together in step",
         "two people walk forward side by side"],
        ["a person walks forward", "a person walks beside the other, in step"],
        ["a person walks forward", "a person walks beside the other, in step"]),
    "pull up (B sits, A pulls B up)": (
        ["pull up (B sits, A pulls B up)", "one person pulls the other up from sitting",
         "a person helps a seated person to stand up", "pull up from sitting"],
        ["a person pulls the other person up by the hand", "a person helps the other stand up"],
        ["a person sits and is pulled up to standing", "a seated person is helped up"]),
    "alternating squats": (
        ["alternating squats", "two people take turns doing squats",
         "squats facing each other, one after the other", "two people squat in turn"],
        ["a person squats", "a person does squats in place", "a person squats, taking turns with the other"],
        ["a person squats", "a person does squats in place", "a person squats, taking turns with the other"]),
}
SALSA_CAPTIONS = (
    ["a couple dances salsa, one leading and one following", "two people dance salsa together",
     "salsa dance, one person leads and the other follows", "salsa with a lead",
     "a salsa couple dancing, holding hands"],
    ["a person leads a salsa dance", "the lead of a salsa couple", "a person dances salsa, leading"],
    ["a person follows the partner's lead in a salsa dance", "the follow of a salsa couple",
     "a person dances salsa, following"],
)


def clip_caption(description: str) -> str:
    """A single clip's caption from its CLIPS.tsv description: the part before the first ``;`` with
    the ``(subject #N)`` note and source remarks removed (``"walking; CMU subject unknown"`` ->
    ``"walking"``, ``"martial arts walks (subject #135): Empi"`` -> ``"martial arts walks: Empi"``)."""
    import re
    text = description.split(";")[0]
    text = re.sub(r"\s*\((?:subject|CMU subject|CMU subjects)[^)]*\)", "", text)
    return " ".join(text.split()).strip() or description.strip()


def _pair_captions(description: str):
    shared, a, b = PAIR_CAPTIONS.get(description, ([description], None, None))
    return list(shared), (list(a) if a else None), (list(b) if b else None)


def _load_two(folder: Path, fa: str, fb: str, rejected: list, bone_scales=None):
    """Two BVH files of one take (one shared world frame), cut to their common frames and
    canonicalised together: ``(joints [2, T, 22, 3], [info_a, info_b])``, or ``None`` with the reason
    added to ``rejected``."""
    loaded = []
    for f in (fa, fb):
        try:
            loaded.append(load_bvh_joints(folder / f, target_fps=FPS, bone_scales=_scales_for(bone_scales)))
        except ValueError as e:
            rejected.append({"file": f, "reason": str(e)})
    if len(loaded) < 2:
        return None
    (ja, ia), (jb, ib) = loaded
    T = min(len(ja), len(jb))
    if T < 2:
        rejected.append({"file": f"{fa}+{fb}", "reason": f"only {T} common frame(s)"})
        return None
    j1, j2, _ = canonicalize_pair(ja[:T], jb[:T])
    return np.stack([j1, j2]), [ia, ib]


def _load_pairs(root: Path, with_features: bool = True):
    rows = _read_tsv(root / "pairs" / "PAIRS.tsv", ("description", "file_A", "file_B"))
    records, rejected = [], []
    for row in rows:
        fa, fb = row["file_A"], row["file_B"]
        two = _load_two(root / "pairs", fa, fb, rejected)
        if two is None:
            continue
        joints, (ia, ib) = two
        T = joints.shape[1]
        shared, c1, c2 = _pair_captions(row["description"].strip())
        rec = {
            "name": f"{Path(fa).stem.replace('_30fps', '')}+{Path(fb).stem.replace('_30fps', '')}",
            "caption": shared[0],
            "captions": shared,
            "captions1": c1,
            "captions2": c2,
            "leader": None,
            "group": "pairs",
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


def _load_salsa(root: Path, with_features: bool = True, bone_scales=None):
    """The salsa trials of ``<root>/salsa/PAIRS.tsv``: lead = person 1, follow = person 2."""
    folder = root / "salsa"
    if not (folder / "PAIRS.tsv").is_file():
        return [], []
    rows = _read_tsv(folder / "PAIRS.tsv", ("trial", "file_lead", "file_follow"))
    records, rejected = [], []
    for row in rows:
        fl, ff = row["file_lead"], row["file_follow"]
        two = _load_two(folder, fl, ff, rejected, bone_scales)
        if two is None:
            continue
        joints, (il, i_f) = two
        T = joints.shape[1]
        shared, c1, c2 = SALSA_CAPTIONS
        rec = {
            "name": f"{Path(fl).stem}+{Path(ff).stem}",
            "caption": shared[0], "captions": list(shared),
            "captions1": list(c1), "captions2": list(c2),
            "leader": 1, "group": "salsa",
            "joints": _f32(joints), "mask": None, "kind": "pair", "files": [fl, ff],
            "fps": FPS, "frames": T, "info": [il, i_f],
        }
        if with_features:
            rec["features"] = _f32(encode(joints))
        records.append(rec)
    return records, rejected


SINGLE_FOLDERS = ("single", "single_more", "single_mp")


def _listed_name(folder: str, f: str) -> str:
    """How a rejected single file is named: plain in ``single/``, with its folder elsewhere."""
    return f if folder == "single" else f"{folder}/{f}"


def _scales_for(bone_scales):
    """``bone_scales`` is None, one ``{"legs", "arms", "torso"}`` dict for every file, or a function
    called once per file that returns such a dict (a new body for every person)."""
    return bone_scales() if callable(bone_scales) else bone_scales


def _load_singles(root: Path, with_features: bool = True, folders=SINGLE_FOLDERS, bone_scales=None):
    records, rejected = [], []
    for folder in folders:
        if folder != "single" and not (root / folder / "CLIPS.tsv").is_file():
            continue
        recs, rej = _load_single_folder(root, folder, with_features, bone_scales)
        records += recs
        rejected += rej
    return records, rejected


def _load_single_folder(root: Path, folder: str, with_features: bool, bone_scales=None):
    rows = _read_tsv(root / folder / "CLIPS.tsv", ("file", "description"))
    records, rejected = [], []
    listed = set()
    for row in rows:
        f = row["file"]
        listed.add(f)
        try:
            j, info = load_bvh_joints(root / folder / f, target_fps=FPS,
                                      bone_scales=_scales_for(bone_scales))
            jc, _ = canonicalize_single(j)
        except ValueError as e:
            rejected.append({"file": _listed_name(folder, f), "reason": str(e)})
            continue
        caption = clip_caption(row["description"]) if folder != "single" else row["description"].strip()
        rec = {
            "name": Path(f).stem,
            "caption": caption,
            "captions": [caption],
            "group": folder,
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
    for p in sorted((root / folder).glob("*.bvh")):
        if p.name not in listed:
            rejected.append({"file": _listed_name(folder, p.name),
                             "reason": "not listed in CLIPS.tsv (no caption)"})
    return records, rejected


def _warn(rejected: list):
    for r in rejected:
        warnings.warn(f"skipped {r['file']}: {r['reason']}", stacklevel=3)


# the items the demo checkpoint's recipe keeps out of every stage (tools/train_demo.sh's HOLDOUT, the
# model card's held-out numbers): pairs by their record names, single clips by their stems
DEMO_HOLDOUT = ("20_05+21_05", "007_10", "005_16", "006_09", "002_03", "60_12+61_12", "94_14", "135_05",
                "test_jumping_1")
# what the demo recipe's last DiT stage keeps out (tools/train_demo.sh's DIT_HOLDOUT): the same without the
# synchronized walk, which stays out of every VAE stage and so out of the reconstruction numbers
DEMO_DIT_HOLDOUT = tuple(h for h in DEMO_HOLDOUT if h != "20_05+21_05")


def pair_files(root) -> dict:
    """The BVH files of every two-person take, as the two listings name them: ``{"pairs": [(file_A,
    file_B)], "salsa": [(lead, follow)]}`` (paths; a listing that is absent gives ``[]``). For code that
    reads the real takes file by file (`eval physics --bvh`), without loading them."""
    r = _cmu_root(root)
    out = {}
    for group, cols in (("pairs", ("file_A", "file_B")), ("salsa", ("file_lead", "file_follow"))):
        tsv = r / group / "PAIRS.tsv"
        rows = _read_tsv(tsv, cols) if tsv.is_file() else []
        out[group] = [(r / group / row[cols[0]], r / group / row[cols[1]]) for row in rows]
    return out


def load_cmu_pairs(root, with_features: bool = True) -> list:
    """The real two-person takes listed in ``<root>/pairs/PAIRS.tsv`` (``root`` = ``shared/data/cmu``
    or ``shared/data``). Each record's ``joints`` is ``[2, T, 22, 3]``, file_A first, both people in
    the pair's canonical frame; ``features`` ``[2, T-1, 262]``."""
    records, rejected = _load_pairs(_cmu_root(root), with_features)
    _warn(rejected)
    return records


def load_cmu_salsa(root, with_features: bool = True, bone_scales=None) -> list:
    """The salsa trials of ``<root>/salsa/PAIRS.tsv`` (none when the folder is absent): ``joints``
    ``[2, T, 22, 3]``, the lead first, both in the pair's canonical frame; ``leader=1``."""
    records, rejected = _load_salsa(_cmu_root(root), with_features, bone_scales)
    _warn(rejected)
    return records


def load_cmu_singles(root, with_features: bool = True, folders=SINGLE_FOLDERS, bone_scales=None) -> list:
    """The one-person clips listed in ``<root>/<folder>/CLIPS.tsv`` for each of ``folders`` (default
    ``single``, ``single_more``, ``single_mp``; a missing optional folder is skipped): ``joints``
    ``[T, 22, 3]`` canonical (own floor, facing +Z at frame 0), ``features`` ``[T-1, 262]``.
    ``bone_scales``: see ``bvh.load_bvh_joints`` (body-proportion augmentation)."""
    records, rejected = _load_singles(_cmu_root(root), with_features, folders, bone_scales)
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
    ``salsa``, ``singles`` (the ``single/`` folder), ``single_more``, ``single_mp``; a missing optional
    folder reports zero sequences) the bone maps its files were read with and the converter T-pose
    frames dropped (``skeletons``), the sequence count, people, frames at 30 fps, total minutes, the largest per-frame
    joint step (m), the ``suspect`` sequences whose joints jump more than ``GLITCH_STEP_M`` in a
    frame (kept: real data has glitches) and the rejected files ``[{"file", "reason"}]``. A broken
    file or a missing list is reported, never raised."""
    r = _cmu_root(root)
    out = {"root": str(r)}
    loaders = [("pairs", _load_pairs, 2), ("salsa", _load_salsa, 2)]
    loaders += [(DATA_CHECK_KEYS.get(folder, folder),
                 lambda root, with_features, f=folder: _load_singles(root, with_features, (f,)), 1)
                for folder in SINGLE_FOLDERS]
    for key, loader, people in loaders:
        try:
            records, rejected = loader(r, with_features=True)
        except ValueError as e:
            records, rejected = [], [{"file": key, "reason": str(e)}]
        out[key] = _summary(records, rejected, people)
        out[key]["skeletons"] = _skeletons(records)
    return out


#: data_check's key of each single folder (``single/`` keeps its historical key)
DATA_CHECK_KEYS = {"single": "singles"}


def _skeletons(records: list) -> dict:
    """``{bone map: file count}`` of the loaded records, and how many had a T-pose frame dropped."""
    counts, dropped = {}, 0
    for r in records:
        infos = r.get("info")
        for i in (infos if isinstance(infos, list) else [infos]):
            if not i:
                continue
            counts[i["bone_map"]] = counts.get(i["bone_map"], 0) + 1
            dropped += bool(i["dropped_first_frame"])
    return {"bone_maps": counts, "tpose_frames_dropped": dropped}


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
        crops = [canonicalize_single(c)[0] for c in _common_crops(sa, sb, rng, max_frames)]
        T = len(crops[0])
        yaw = float(rng.uniform(-np.pi, np.pi)) if random_yaw else 0.0
        side = 1.0 if rng.random() < 0.5 else -1.0
        j2 = crops[1] @ rot_y(yaw).T + np.array([side * offset, 0.0, 0.0])
        joints = np.stack([crops[0], j2])
        out.append({
            "name": f"indep:{sa['name']}+{sb['name']}",
            "caption": f"one person {sa['caption']}; the other person {sb['caption']}",
            "captions": [f"one person {sa['caption']}; the other person {sb['caption']}"],
            "captions1": [sa["caption"]],
            "captions2": [sb["caption"]],
            "leader": None,
            "group": "independent",
            "joints": _f32(joints),
            "features": _f32(encode(joints)),
            "mask": "independent",
            "kind": "independent",
            "files": list(sa.get("files", [])) + list(sb.get("files", [])),
            "fps": FPS,
            "frames": T,
        })
    return out


def _common_crops(sa: dict, sb: dict, rng, max_frames: int | None) -> list:
    """Random crops of one common length ``T = min(len_a, len_b, max_frames)`` of two clips' joints
    (float64 ``[T, 22, 3]`` each, as stored)."""
    T = min(len(sa["joints"]), len(sb["joints"]))
    if max_frames is not None:
        T = min(T, int(max_frames))
    crops = []
    for s in (sa, sb):
        start = int(rng.integers(0, len(s["joints"]) - T + 1))
        crops.append(np.asarray(s["joints"][start:start + T], dtype=np.float64))
    return crops


def side_walk_pairs(singles: list, rng, n: int, *, gap: tuple = (0.7, 0.9), max_frames: int | None = None,
                    min_frames: int = 60, min_straightness: float = 0.95, max_speed_ratio: float = 1.15) -> list:
    """``n`` pairs of two people walking side by side, composed from two different straight single
    walks (a caption with "walk", pelvis path straightness >= ``min_straightness``, at least
    ``min_frames``; speeds within ``max_speed_ratio`` of each other, so the two stay abreast).

    The real data has 2 s of two people walking side by side (one CMU pair outside the hold-out); the
    single walks are many and straight. Each person is a crop of common length, turned about +y so that
    its walk (net pelvis displacement) goes along +Z from XZ = 0, floor 0; person 2 is moved ``gap``
    metres (uniform in the range) to a random side along X. Caption and per-person captions: one
    phrasing each of the CMU "synchronized walk" (``PAIR_CAPTIONS``), in turn, so that ``n`` pairs make
    ``n`` training examples. ``group="pairs"`` (they weigh within the real
    pairs' share), ``mask=None`` (every mask), ``kind="composed"``. Returns [] when no two clips
    qualify."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    walks = []
    for s in singles:
        j = np.asarray(s["joints"], dtype=np.float64)
        if "walk" not in s["caption"].lower() or len(j) < min_frames:
            continue
        st = person_stats(j)
        if st["straightness"] >= min_straightness and st["speed_m_s"] > 0.3:
            walks.append((s, st["speed_m_s"]))
    if len(walks) < 2:
        return []
    shared, own1, own2 = PAIR_CAPTIONS["synchronized walk"]
    couples = [(a, b) for a in range(len(walks)) for b in range(len(walks)) if a != b
               and max(walks[a][1], walks[b][1]) / min(walks[a][1], walks[b][1]) <= max_speed_ratio]
    if not couples:
        return []
    out = []
    while len(out) < n:
        a, b = couples[int(rng.integers(0, len(couples)))]
        sa, sb = walks[a][0], walks[b][0]
        crops = []
        for j in _common_crops(sa, sb, rng, max_frames):
            j = j - np.array([j[0, 0, 0], 0.0, j[0, 0, 2]])
            j[..., 1] -= j[..., 1].min()
            d = j[-1, 0, [0, 2]]
            yaw = float(np.arctan2(d[0], d[1]))           # heading of the walk, from +Z towards +X
            crops.append(j @ rot_y(-yaw).T)
        side = 1.0 if rng.random() < 0.5 else -1.0
        j2 = crops[1] + np.array([side * float(rng.uniform(*gap)), 0.0, 0.0])
        joints = np.stack([crops[0], j2])
        T = len(joints[0])
        i = len(out)
        out.append({
            "name": f"walk2:{sa['name']}+{sb['name']}",
            "caption": shared[i % len(shared)],
            "captions": [shared[i % len(shared)]],
            "captions1": [own1[i % len(own1)]],
            "captions2": [own2[i % len(own2)]],
            "leader": None,
            "group": "pairs",
            "joints": _f32(joints),
            "features": _f32(encode(joints)),
            "mask": None,
            "kind": "composed",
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
