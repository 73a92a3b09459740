"""A small BVH reader: parser, forward kinematics, and a loader onto the 22 SMPL-style joints.

Why our own parser. BVH is a tiny format (a joint tree with offsets and channel lists, then one line of
numbers per frame), and no maintained Python library fits: the ``bvh`` package on PyPI has had no
release since 2017 and only exposes the parsed text (no forward kinematics, slow per-value access);
the bigger motion libraries pull in heavy dependencies for what is ~200 lines here. So this module
parses BVH itself, with numpy only, and is tested on files the tests write with hand-checkable poses
and on the real CMU files in ``shared/data/cmu``.

Conventions of the format as implemented here:
- every joint's rotation channels are applied in the order the file lists them, Euler angles in
  degrees: ``CHANNELS 3 Zrotation Yrotation Xrotation`` means ``R = Rz @ Ry @ Rx``;
- a joint's position channels (normally only the root's) replace the matching components of its
  ``OFFSET``;
- ``p_j = p_parent + G_parent @ t_j`` and ``G_j = G_parent @ R_j`` (column vectors);
- ``End Site`` blocks are kept as extra offsets of their joint (``BVH.end_sites``).

Errors: anything unreadable raises ``ValueError`` naming the file and what is wrong.
"""
from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..motion import bonemap as _bonemap
from ..motion.rotations import euler_to_matrix
from ..motion.skeleton import JOINT_NAMES, NUM_JOINTS

FPS = 30
_CHANNEL_NAMES = {"Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation"}


@dataclass
class BVH:
    """A parsed BVH file (units of the file, usually cm or inches-like units).

    - ``names``: joint names ``[J]`` (End Sites excluded), depth-first as in the file;
    - ``parents``: int ``[J]``, -1 for a root; always smaller than the joint's own index;
    - ``offsets``: float64 ``[J, 3]``, each joint's offset from its parent;
    - ``channels``: per joint, the tuple of its channel names in file order;
    - ``end_sites``: joint index -> list of End Site offsets ``[3]`` of that joint;
    - ``frame_time``: seconds per frame; ``motion``: float64 ``[F, C]``, one row per frame.
    """
    names: list
    parents: np.ndarray
    offsets: np.ndarray
    channels: list
    end_sites: dict
    frame_time: float
    motion: np.ndarray
    source: str = "<string>"
    channel_start: list = field(default_factory=list)

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def fps(self) -> float:
        """Frames per second, snapped to the nearest integer when within 0.1% of it
        (``Frame Time: 0.016667`` -> 60)."""
        fps = 1.0 / self.frame_time
        r = round(fps)
        return float(r) if r > 0 and abs(fps - r) <= 1e-3 * r else fps

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise ValueError(f"{self.source}: no joint named {name!r}") from None


# ----------------------------------------------------------------------------- parsing

def _read_text(path: Path) -> str:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ValueError(f"{path}: cannot read BVH file ({e.strerror or e})") from None
    if b"\x00" in data[:4096]:
        raise ValueError(f"{path}: not a text BVH file (binary data)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def read_bvh(path) -> BVH:
    """Parse the BVH file at ``path``. Raises ``ValueError`` naming the file on any problem."""
    p = Path(path)
    return parse_bvh(_read_text(p), source=str(p))


def parse_bvh(text: str, source: str = "<string>") -> BVH:
    """Parse BVH text (``HIERARCHY`` ... ``MOTION`` ...). ``source`` names it in error messages."""
    m = re.search(r"^\s*MOTION\b", text, flags=re.MULTILINE)
    if m is None:
        raise ValueError(f"{source}: not a BVH file (no MOTION section)")
    header, body = text[:m.start()], text[m.end():]
    names, parents, offsets, channels, end_sites = _parse_hierarchy(header.split(), source)
    starts, n = [], 0
    for ch in channels:
        starts.append(n)
        n += len(ch)

    fm = re.search(r"^\s*Frames:\s*(\S+)", body, flags=re.MULTILINE)
    tm = re.search(r"^\s*Frame\s+Time:\s*(\S+)", body, flags=re.MULTILINE)
    if fm is None or tm is None:
        raise ValueError(f"{source}: MOTION section lacks 'Frames:' or 'Frame Time:'")
    try:
        frames = int(fm.group(1))
        frame_time = float(tm.group(1))
    except ValueError:
        raise ValueError(f"{source}: bad 'Frames:' ({fm.group(1)!r}) or 'Frame Time:' "
                         f"({tm.group(1)!r})") from None
    if frames < 1:
        raise ValueError(f"{source}: the file declares {frames} frames; it needs at least 1")
    if not (frame_time > 0.0 and np.isfinite(frame_time)):
        raise ValueError(f"{source}: Frame Time must be positive, got {frame_time}")
    data_text = body[max(fm.end(), tm.end()):]
    eol = data_text.find("\n")
    data_text = data_text[eol + 1:] if eol >= 0 else ""
    values = _parse_numbers(data_text, source)
    if n == 0:
        raise ValueError(f"{source}: the hierarchy has no channels")
    if values.size != frames * n:
        raise ValueError(f"{source}: declares {frames} frames of {n} channels "
                         f"({frames * n} values) but holds {values.size} values"
                         + (" (truncated?)" if values.size < frames * n else ""))
    motion = values.reshape(frames, n)
    if not np.all(np.isfinite(motion)):
        raise ValueError(f"{source}: motion data contains NaN or inf")
    return BVH(names=names, parents=np.asarray(parents, dtype=np.int64),
               offsets=np.asarray(offsets, dtype=np.float64).reshape(-1, 3), channels=channels,
               end_sites=end_sites, frame_time=frame_time, motion=motion, source=source,
               channel_start=starts)


def _parse_numbers(text: str, source: str) -> np.ndarray:
    if not text.strip():
        return np.zeros(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        values = np.fromstring(text, dtype=np.float64, sep=" ")
    expected = len(text.split())
    if values.size != expected:
        # find the first bad token for the message
        for k, tok in enumerate(text.split()):
            try:
                float(tok)
            except ValueError:
                raise ValueError(f"{source}: bad number {tok[:40]!r} at motion value {k}") from None
        raise ValueError(f"{source}: could not parse the motion data")
    return values


def _parse_hierarchy(tokens: list, source: str):
    names, parents, offsets, channels, end_sites = [], [], [], [], {}
    pos = 0

    def need(what: str) -> str:
        nonlocal pos
        if pos >= len(tokens):
            raise ValueError(f"{source}: hierarchy ends early, expected {what}")
        tok = tokens[pos]
        pos += 1
        return tok

    def expect(word: str):
        tok = need(repr(word))
        if tok != word:
            raise ValueError(f"{source}: expected {word!r} in the hierarchy, got {tok!r}")

    def floats(k: int, what: str):
        out = []
        for _ in range(k):
            tok = need(what)
            try:
                out.append(float(tok))
            except ValueError:
                raise ValueError(f"{source}: bad number {tok!r} in {what}") from None
        return out

    def joint(parent: int):
        name = need("a joint name")
        if name in names:
            raise ValueError(f"{source}: duplicate joint name {name!r}")
        idx = len(names)
        names.append(name)
        parents.append(parent)
        offsets.append([0.0, 0.0, 0.0])
        channels.append(())
        expect("{")
        while True:
            tok = need("'}'")
            if tok == "}":
                return
            if tok == "OFFSET":
                offsets[idx] = floats(3, f"OFFSET of {name}")
            elif tok == "CHANNELS":
                cnt = need(f"channel count of {name}")
                try:
                    k = int(cnt)
                except ValueError:
                    raise ValueError(f"{source}: bad channel count {cnt!r} of {name}") from None
                chs = tuple(need(f"channels of {name}") for _ in range(k))
                bad = [c for c in chs if c not in _CHANNEL_NAMES]
                if bad or k < 0:
                    raise ValueError(f"{source}: joint {name} has unknown channels {bad}")
                channels[idx] = chs
            elif tok == "JOINT":
                joint(idx)
            elif tok == "End":
                need("'Site'")
                expect("{")
                expect("OFFSET")
                end_sites.setdefault(idx, []).append(np.array(floats(3, f"End Site of {name}")))
                expect("}")
            else:
                raise ValueError(f"{source}: unexpected {tok!r} inside joint {name}")

    if not tokens or tokens[0] != "HIERARCHY":
        raise ValueError(f"{source}: not a BVH file (it does not start with HIERARCHY)")
    pos = 1
    while pos < len(tokens):
        expect("ROOT")
        joint(-1)
    if not names:
        raise ValueError(f"{source}: the hierarchy has no ROOT joint")
    return names, parents, offsets, channels, end_sites


# ----------------------------------------------------------------------------- kinematics

def forward_kinematics(bvh: BVH, with_end_sites: bool = False):
    """World positions of every joint, float64 ``[F, J, 3]`` in file units.

    With ``with_end_sites=True`` also returns ``{joint_index: [F, k, 3]}`` with the positions of that
    joint's End Sites.
    """
    F, J = bvh.num_frames, len(bvh.names)
    pos = np.zeros((F, J, 3))
    glob = np.zeros((F, J, 3, 3))
    for j in range(J):
        chans = bvh.channels[j]
        cols = bvh.motion[:, bvh.channel_start[j]:bvh.channel_start[j] + len(chans)]
        local_t = np.broadcast_to(bvh.offsets[j], (F, 3)).copy()
        rot_order, rot_cols = "", []
        for c, name in enumerate(chans):
            axis = "XYZ".index(name[0])
            if name.endswith("position"):
                local_t[:, axis] = cols[:, c]
            else:
                rot_order += name[0]
                rot_cols.append(c)
        local_r = (euler_to_matrix(cols[:, rot_cols], rot_order) if rot_order
                   else np.broadcast_to(np.eye(3), (F, 3, 3)))
        p = bvh.parents[j]
        if p < 0:
            pos[:, j] = local_t
            glob[:, j] = local_r
        else:
            pos[:, j] = pos[:, p] + np.einsum("fij,fj->fi", glob[:, p], local_t)
            glob[:, j] = glob[:, p] @ local_r
    if not with_end_sites:
        return pos
    ends = {j: np.stack([pos[:, j] + glob[:, j] @ off for off in offs], axis=1)
            for j, offs in bvh.end_sites.items()}
    return pos, ends


def resample(x, src_fps: float, dst_fps: float = FPS) -> np.ndarray:
    """Linear resampling along axis 0: ``x [F, ...]`` at ``src_fps`` -> ``[F', ...]`` at ``dst_fps``
    with ``F' = floor((F - 1) * dst / src) + 1`` (frame 0 kept; exact decimation for integer
    ratios such as 60 -> 30)."""
    x = np.asarray(x, dtype=np.float64)
    if not (src_fps > 0 and dst_fps > 0):
        raise ValueError(f"src_fps and dst_fps must be positive, got {src_fps} and {dst_fps}")
    F = x.shape[0]
    if F == 0:
        raise ValueError("x has no frames")
    if abs(src_fps - dst_fps) < 1e-9:
        return x.copy()
    n = int(np.floor((F - 1) * dst_fps / src_fps + 1e-6)) + 1
    u = np.arange(n) * (src_fps / dst_fps)
    i0 = np.clip(np.floor(u + 1e-9).astype(np.int64), 0, F - 1)
    i1 = np.minimum(i0 + 1, F - 1)
    w = np.clip(u - i0, 0.0, 1.0).reshape((n,) + (1,) * (x.ndim - 1))
    return x[i0] * (1.0 - w) + x[i1] * w


# ----------------------------------------------------------------------------- loader

def _mapped_joints(bvh: BVH, bones: dict) -> np.ndarray:
    """World positions ``[F, 22, 3]`` (file units) of the SMPL joints that ``bones`` maps, virtual
    entries included: ``a~b`` is the midpoint of two joints, ``a@end`` joint a's first End Site."""
    entries = [_bonemap.virtual_parts(bones[n]) for n in JOINT_NAMES]
    need_ends = any(kind == "end" for kind, _ in entries)
    pos, ends = forward_kinematics(bvh, with_end_sites=True) if need_ends else (forward_kinematics(bvh), {})
    out = np.zeros((bvh.num_frames, NUM_JOINTS, 3))
    for j, (kind, parts) in enumerate(entries):
        idx = [bvh.index(b) for b in parts]
        if kind == "mid":
            out[:, j] = 0.5 * (pos[:, idx[0]] + pos[:, idx[1]])
        elif kind == "end":
            if idx[0] not in ends:
                raise ValueError(f"{bvh.source}: joint {parts[0]!r} has no End Site (bone map entry "
                                 f"{bones[JOINT_NAMES[j]]!r})")
            out[:, j] = ends[idx[0]][:, 0]
        else:
            out[:, j] = pos[:, idx[0]]
    return out


_LEG_JOINTS = {"left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
               "left_foot", "right_foot"}
_ARM_JOINTS = {"left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist"}


def body_part_of_bones(bvh: BVH, bones: dict) -> list:
    """Per BVH joint, the body part its bone (parent -> joint) belongs to: ``"legs"`` below a mapped
    hip, ``"arms"`` below a mapped shoulder, else ``"torso"`` (the root's own entry is ``"torso"``)."""
    smpl_of = {}
    for n in JOINT_NAMES:
        for b in _bonemap.virtual_parts(bones[n])[1]:
            smpl_of.setdefault(bvh.index(b), n)
    parts = []
    for j in range(len(bvh.names)):
        part, p = "torso", int(bvh.parents[j])
        while p >= 0:
            if p in smpl_of:
                name = smpl_of[p]
                part = "legs" if name in _LEG_JOINTS else "arms" if name in _ARM_JOINTS else "torso"
                break
            p = int(bvh.parents[p])
        parts.append(part)
    return parts


def scaled_skeleton(bvh: BVH, bones: dict, scales: dict) -> BVH:
    """A copy of ``bvh`` whose bone offsets (End Sites too) are scaled per body part
    (``body_part_of_bones``; ``scales`` maps ``legs``/``arms``/``torso`` to a factor, 1 if absent) and
    whose root translation is scaled by the legs' factor, so that the feet stay on the floor and the
    stride follows the leg length. The rotations are the captured ones."""
    bad = {k: v for k, v in scales.items() if k not in ("legs", "arms", "torso") or not v > 0}
    if bad:
        raise ValueError(f"bone_scales: expected positive factors for legs/arms/torso, got {bad}")
    parts = body_part_of_bones(bvh, bones)
    f = np.array([float(scales.get(p, 1.0)) for p in parts])
    motion = bvh.motion.copy()
    root = int(np.flatnonzero(bvh.parents < 0)[0])
    for c, name in enumerate(bvh.channels[root]):
        if name.endswith("position"):
            motion[:, bvh.channel_start[root] + c] *= float(scales.get("legs", 1.0))
    ends = {j: [o * f[j] for o in offs] for j, offs in bvh.end_sites.items()}
    return BVH(names=bvh.names, parents=bvh.parents, offsets=bvh.offsets * f[:, None], channels=bvh.channels,
               end_sites=ends, frame_time=bvh.frame_time, motion=motion, source=bvh.source,
               channel_start=bvh.channel_start)


TPOSE_JUMP_M = 0.25     # a converter's T-pose frame: some joint jumps at least this far to frame 1
TPOSE_SPEED_MS = 6.0    # ... and faster than this (m/s), which no captured limb does between frames


LEAD_IN_MAX_S = 0.25    # at most this much of the start is taken for a converter's blend out of the T-pose


def converter_lead_in(joints: np.ndarray, fps: float) -> int:
    """How many leading frames of ``joints [F, 22, 3]`` (metres, source rate) to drop when frame 0 is
    a converter's T-pose: frame 0, and the frames after it that still move faster than
    ``TPOSE_SPEED_MS`` (some converters blend out of the T-pose over a few frames), at most
    ``LEAD_IN_MAX_S`` seconds."""
    n, limit = 1, max(1, int(round(LEAD_IN_MAX_S * fps)))
    while n < min(limit, len(joints) - 2):
        speed = float(np.linalg.norm(joints[n + 1] - joints[n], axis=-1).max()) * fps
        if speed < TPOSE_SPEED_MS:
            break
        n += 1
    return n


def converter_tpose_first(joints: np.ndarray, fps: float) -> bool:
    """Whether frame 0 of ``joints [F, 22, 3]`` (metres, source rate) is a T-pose a BVH converter put
    before the capture: some joint jumps at least ``TPOSE_JUMP_M`` and faster than ``TPOSE_SPEED_MS``
    from frame 0 to frame 1. Used where a bone map says ``"drop_first_frame": "auto"``."""
    if len(joints) < 2:
        return False
    jump = float(np.linalg.norm(joints[1] - joints[0], axis=-1).max())
    return jump >= TPOSE_JUMP_M and jump * fps >= TPOSE_SPEED_MS



def load_bvh_joints(path, bone_map=None, target_fps: float = FPS, *, units_to_m: float | None = None,
                    drop_first_frame: bool | None = None, bone_map_dir=None, bone_scales: dict | None = None):
    """Load a humanoid BVH onto the 22 SMPL-style joints.

    ``path``: the BVH file. ``bone_map``: ``None`` (auto-detect among the user's and the shipped
    bone-map presets, see ``motion/bonemap.py``; only ``bone_map_dir`` when given), a preset name, a path
    to a bone-map JSON, or a bone-map dict. ``units_to_m`` and ``drop_first_frame`` override the
    bone map's ``"units_to_m"`` (default 0.01, cm) and ``"drop_first_frame"`` (true: drop frame 0,
    a T-pose a converter added; false: keep it; default ``"auto"``: drop it when it is one,
    ``converter_tpose_first``).

    ``bone_scales`` (optional, ``{"legs": f, "arms": f, "torso": f}``): forward kinematics with those
    body parts' bones scaled (``scaled_skeleton``), a body-proportion augmentation of the captured
    rotations.

    Returns ``(joints, info)``: joints float64 ``[T, 22, 3]`` in metres, y-up, in the file's world
    frame (not canonicalised), resampled to ``target_fps`` by linear interpolation; ``info`` holds
    ``path, bone_map, bone_map_score, bones ({smpl_name: bone}), units_to_m, source_fps,
    source_frames, dropped_first_frame, fps, frames``.
    Raises ``ValueError`` naming the file for unreadable files, unknown skeletons or too few frames.
    """
    path = Path(path)
    bvh = read_bvh(path)
    score = 1.0
    if bone_map is None:
        name, score = _bonemap.auto_detect(bvh.names, path=bone_map_dir)
        if name is None:
            raise ValueError(f"{path}: no bone-map preset (user or shipped) matches this skeleton "
                             f"(root {bvh.names[0]!r}); pass bone_map=")
        bmap = _bonemap.find_bone_map(name, path=bone_map_dir)
    elif isinstance(bone_map, dict):
        bmap = _bonemap.validate_bone_map(bone_map)
    else:
        bmap = _bonemap.find_bone_map(str(bone_map), path=bone_map_dir)
    try:
        bones = _bonemap.resolve(bmap, bvh.names)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None

    scale = float(bmap.get("units_to_m", 0.01) if units_to_m is None else units_to_m)
    if not (scale > 0 and np.isfinite(scale)):
        raise ValueError(f"units_to_m must be positive, got {scale}")
    drop = bmap.get("drop_first_frame", "auto") if drop_first_frame is None else drop_first_frame
    if drop != "auto":
        drop = bool(drop)
    if not target_fps > 0:
        raise ValueError(f"target_fps must be positive, got {target_fps}")

    if bone_scales:
        bvh = scaled_skeleton(bvh, bones, bone_scales)
    joints = _mapped_joints(bvh, bones) * scale
    if str(bmap.get("up_axis", "y")).lower() == "z":
        joints = joints @ np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]).T
    if drop == "auto":
        drop = converter_tpose_first(joints, bvh.fps)
    lead_in = converter_lead_in(joints, bvh.fps) if drop else 0
    joints = joints[lead_in:]
    if joints.shape[0] < 2:
        raise ValueError(f"{path}: only {joints.shape[0]} usable frame(s); need at least 2")
    src_fps = bvh.fps
    joints = resample(joints, src_fps, target_fps)
    assert joints.shape[1:] == (NUM_JOINTS, 3)
    info = {
        "path": str(path),
        "bone_map": bmap.get("name"),
        "bone_map_score": float(score),
        "bones": bones,
        "units_to_m": scale,
        "source_fps": src_fps,
        "source_frames": bvh.num_frames,
        "dropped_first_frame": bool(lead_in),
        "dropped_lead_in_frames": int(lead_in),
        "fps": float(target_fps),
        "frames": int(joints.shape[0]),
    }
    return joints, info
