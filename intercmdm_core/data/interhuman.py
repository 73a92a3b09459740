"""InterHuman loader, for the dataset as InterGen distributes it.

Layout (``root`` is the folder that holds these):

    root/motions_processed/person1/<id>.npy   raw motion of person 1, float [T, C]
    root/motions_processed/person2/<id>.npy   raw motion of person 2, same T
    root/annots/<id>.txt                      captions, one per line
    root/split/train.txt | val.txt | test.txt ids, one per line (``root/<split>.txt`` is also read,
                                              as InterGen's own config points there)
    root/ignore_list.txt (optional)           ids to skip (InterGen's list)

Raw npy columns, as InterGen's ``load_motion`` reads them: ``[0 : 22*3]`` are the positions (metres,
**z-up**, 30 fps) of the first 22 of 62 joints (the SMPL-22 order of ``skeleton.JOINT_NAMES``);
``[62*3 : 62*3 + 21*6]`` are the 6D rotations of joints 1..21 (SMPL's local rotations).

Processing (SPEC section 2, InterGen's ``process_motion_np`` + ``rigid_transform``), all done by
``motion/features.py``: z-up -> y-up; clip to the wanted length; the pair goes into person 1's canonical
frame (each person floored at its own lowest y, person 1's first-frame root at XZ = 0 facing +Z,
person 2 moved rigidly with person 1); contacts; the 262-d features. A motion of ``T`` frames gives
``T - 1`` feature frames (the last frame only feeds the last velocity), so ``seq_frames + 1`` raw
frames are cropped to give exactly ``seq_frames`` (default 300) feature frames. Shorter motions are
padded at the end (see ``pad``) and carry a validity ``mask``.

Broken files (unreadable, truncated, wrong shape, non-finite values, missing partner or caption file,
too short) are *reported and skipped*: they land in ``dataset.rejected`` as ``(id, reason)`` and in the
log, never in an exception. The dataset classes here are shared with ``interx.py``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from ..motion import features as F
from ..motion.features import VEL
from ..motion.skeleton import NUM_JOINTS

log = logging.getLogger(__name__)

__all__ = [
    "InterHumanDataset", "PairDataset", "PairRecord", "PairSequence", "read_split", "read_captions",
    "pair_features", "fit_length", "load_interhuman_npy",
]

FPS = 30
INTERHUMAN_JOINTS = 62                  # joints whose positions a raw file holds
ROT_START = INTERHUMAN_JOINTS * 3       # column of the 6D rotations (joints 1..21)
ROT_COLS = (NUM_JOINTS - 1) * 6
# errors that say the setup, not a file, is broken: never swallowed as a rejected file
_FATAL = (ImportError, MemoryError)


# ----------------------------------------------------------------------------- small readers

def read_split(root, split: str, folders: Sequence[str] = ("split", "splits", "")) -> list[str]:
    """Ids of ``split`` (``train``/``val``/``test``/``all``...) from ``root/<folder>/<split>.txt``.

    One id per line; blank lines and surrounding whitespace are dropped, a trailing ``.npy``/``.npz``
    is removed; duplicates keep their first position. The first folder that has the file wins.
    Raises ValueError naming the paths tried when none exists.
    """
    root = Path(root)
    tried = []
    for folder in folders:
        path = root / folder / f"{split}.txt" if folder else root / f"{split}.txt"
        tried.append(str(path))
        if path.is_file():
            ids, seen = [], set()
            for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
                s = line.strip()
                for ext in (".npy", ".npz"):
                    if s.endswith(ext):
                        s = s[: -len(ext)]
                if s and s not in seen:
                    seen.add(s)
                    ids.append(s)
            return ids
    raise ValueError(f"split {split!r}: no split file found (tried {', '.join(tried)})")


def read_captions(path) -> list[str]:
    """Captions of one sequence: one per line, stripped, empty lines dropped."""
    text = Path(path).read_text(encoding="utf-8", errors="replace")
    return [line.strip() for line in text.splitlines() if line.strip()]


def _read_id_list(path: Path) -> set[str]:
    if not path.is_file():
        return set()
    return {s.strip() for s in path.read_text(encoding="utf-8", errors="replace").splitlines() if s.strip()}


# ----------------------------------------------------------------------------- features

def pair_features(j1, j2, rot6d1=None, rot6d2=None):
    """A pair in one shared **y-up** world frame -> canonical features.

    - ``j1``, ``j2``: ``[T, 22, 3]`` metres, y-up, 30 fps, same T (T >= 2).
    - ``rot6d1``, ``rot6d2``: optional local 6D rotations of joints 1..21, ``[T, 126]`` or
      ``[T, 21, 6]`` (e.g. from the dataset files); ``None`` lets ``features.encode`` compute them.

    Returns ``(features [2, T-1, 262] float32, joints [2, T, 22, 3] float32 canonical, transform)``
    where ``transform`` is the ``features.CanonicalTransform`` that was applied.
    """
    c1, c2, tr = F.canonicalize_pair(j1, j2)
    f1 = F.encode(c1, rot6d=rot6d1)
    f2 = F.encode(c2, rot6d=rot6d2)
    feats = np.stack([f1, f2]).astype(np.float32)
    return feats, np.stack([c1, c2]).astype(np.float32), tr


def fit_length(features: np.ndarray, seq_frames: int, pad: str = "edge") -> tuple[np.ndarray, int]:
    """Clip or pad features ``[..., T, 262]`` to ``[..., seq_frames, 262]`` along the frame axis.

    Returns ``(features, length)`` with ``length = min(T, seq_frames)`` real frames. Clipping keeps
    the first ``seq_frames`` frames (crop earlier, in ``PairDataset``, to choose another window).
    ``pad="edge"`` holds the last pose: positions, rotations and contacts of the last real frame,
    velocities 0. ``pad="zero"`` pads with zeros, as InterGen does.
    """
    if seq_frames < 1:
        raise ValueError(f"fit_length: seq_frames={seq_frames} must be >= 1")
    if pad not in ("edge", "zero"):
        raise ValueError(f"fit_length: pad={pad!r}; use 'edge' or 'zero'")
    f = np.asarray(features)
    t = f.shape[-2]
    if t == 0:
        raise ValueError("fit_length: features have no frames")
    if t >= seq_frames:
        return f[..., :seq_frames, :].copy(), seq_frames
    extra = seq_frames - t
    if pad == "zero":
        tail = np.zeros(f.shape[:-2] + (extra, f.shape[-1]), dtype=f.dtype)
    else:
        tail = np.repeat(f[..., -1:, :], extra, axis=-2)
        tail[..., VEL] = 0.0
    return np.concatenate([f, tail], axis=-2), t


# ----------------------------------------------------------------------------- dataset base

@dataclass
class PairRecord:
    """One two-person sequence found on disk: ``id``, its files, captions and raw frame count
    (at 30 fps, after any resampling; 0 when unknown until loaded)."""
    id: str
    paths: tuple
    captions: list
    frames: int = 0
    extra: dict = field(default_factory=dict)


@dataclass
class PairSequence:
    """A whole loaded sequence, not clipped or padded.

    - ``features``: float32 ``[2, T-1, 262]`` (person 1 first), canonical frame;
    - ``joints``: float32 ``[2, T, 22, 3]`` metres, y-up, canonical frame, 30 fps;
    - ``captions``: list of str.
    """
    id: str
    features: np.ndarray
    joints: np.ndarray
    captions: list


class PairDataset(Dataset):
    """Base class of the two-person datasets: indexing, clipping/padding, rejection bookkeeping.

    Subclasses fill ``self.records`` (list of ``PairRecord``) and implement
    ``_load_world(record) -> (j1, j2, rot6d1, rot6d2)``: y-up world joints ``[T, 22, 3]`` at 30 fps
    and optional 6D rotations ``[T, 126]`` (or None).

    ``__getitem__`` returns a dict:
    - ``id`` (str), ``caption`` (one caption: the first, or a random one with ``caption="random"``);
    - ``features``: float32 tensor ``[2, seq_frames, 262]``;
    - ``mask``: bool tensor ``[seq_frames]`` (True = real frame); ``length``: int real frames.

    Randomness (``crop="random"``, ``caption="random"``) comes from torch's global generator, which
    a DataLoader seeds per worker.
    """

    name = "pairs"

    def __init__(self, seq_frames: int, crop: str = "start", caption: str = "first", pad: str = "edge",
                 min_frames: int = 16, cache: bool = False):
        if seq_frames < 1:
            raise ValueError(f"{self.name}: seq_frames={seq_frames} must be >= 1")
        if crop not in ("start", "random"):
            raise ValueError(f"{self.name}: crop={crop!r}; use 'start' or 'random'")
        if caption not in ("first", "random"):
            raise ValueError(f"{self.name}: caption={caption!r}; use 'first' or 'random'")
        if pad not in ("edge", "zero"):
            raise ValueError(f"{self.name}: pad={pad!r}; use 'edge' or 'zero'")
        if min_frames < 2:
            raise ValueError(f"{self.name}: min_frames={min_frames} must be >= 2")
        self.seq_frames = int(seq_frames)
        self.crop = crop
        self.caption = caption
        self.pad = pad
        self.min_frames = int(min_frames)
        self.cache = cache
        self._cache: dict[str, tuple] = {}
        self._bad: set[str] = set()
        self.records: list[PairRecord] = []
        self.rejected: list[tuple[str, str]] = []

    # -- bookkeeping ------------------------------------------------------------------------------
    def _captions(self, ident: str, txt: Path):
        """The captions of `ident` from `txt`, or None after rejecting it (missing or empty file)."""
        if not txt.is_file():
            self._reject(ident, f"missing caption file {txt}")
            return None
        caps = read_captions(txt)
        if not caps:
            self._reject(ident, f"caption file {txt} is empty")
            return None
        return caps

    def _reject(self, ident: str, reason: str) -> None:
        self.rejected.append((ident, reason))
        log.warning("%s: skipping %s: %s", self.name, ident, reason)

    def __len__(self) -> int:
        return len(self.records)

    @property
    def ids(self) -> list[str]:
        return [r.id for r in self.records]

    def summary(self) -> dict:
        """Counts for a data check: sequences, frames (30 fps, raw, per pair), minutes, rejected."""
        good = [r for r in self.records if r.id not in self._bad]
        frames = int(sum(r.frames for r in good))
        return {"dataset": self.name, "sequences": len(good), "frames": frames,
                "minutes": frames / FPS / 60.0,
                "rejected": [{"id": i, "reason": why} for i, why in self.rejected]}

    def check(self) -> dict:
        """Load every record fully; move the ones that fail to ``rejected``. Returns ``summary()``."""
        keep = []
        for rec in self.records:
            if rec.id in self._bad:
                continue
            try:
                self._world(rec)
                keep.append(rec)
            except _FATAL:
                raise
            except Exception as exc:                                    # noqa: BLE001 - report, go on
                self._reject(rec.id, f"{type(exc).__name__}: {exc}")
        self.records = keep
        self._bad.clear()
        return self.summary()

    # -- loading ----------------------------------------------------------------------------------
    def _load_world(self, rec: PairRecord):
        raise NotImplementedError

    def _world(self, rec: PairRecord):
        if rec.id in self._cache:
            return self._cache[rec.id]
        j1, j2, r1, r2 = self._load_world(rec)
        t = min(len(j1), len(j2))
        if len(j1) != len(j2):
            log.warning("%s: %s: person 1 has %d frames, person 2 %d; using the first %d",
                        self.name, rec.id, len(j1), len(j2), t)
        if t < self.min_frames:
            raise ValueError(f"{rec.id}: {t} frames, fewer than min_frames={self.min_frames}")
        out = (np.asarray(j1[:t], np.float32), np.asarray(j2[:t], np.float32),
               None if r1 is None else np.asarray(r1[:t], np.float32),
               None if r2 is None else np.asarray(r2[:t], np.float32))
        for a in out:
            if a is not None and not np.all(np.isfinite(a)):
                raise ValueError(f"{rec.id}: motion contains NaN or inf")
        rec.frames = t
        if self.cache:
            self._cache[rec.id] = out
        return out

    def sequence(self, index: int) -> PairSequence:
        """The whole sequence ``index`` (no clipping or padding) in its canonical frame: what VAE
        training (64-frame windows) and evaluation want. Raises ValueError naming the file when
        it cannot be read."""
        rec = self.records[index]
        j1, j2, r1, r2 = self._world(rec)
        feats, joints, _ = pair_features(j1, j2, r1, r2)
        return PairSequence(rec.id, feats, joints, list(rec.captions))

    load_full = sequence

    def sequences(self):
        """Iterate ``sequence`` over every record, skipping (and rejecting) the ones that fail."""
        for i, rec in enumerate(self.records):
            if rec.id in self._bad:
                continue
            try:
                yield self.sequence(i)
            except _FATAL:
                raise
            except Exception as exc:                                    # noqa: BLE001
                self._mark_bad(rec, exc)

    def _window(self, total: int) -> int:
        """Start frame of a crop of ``seq_frames + 1`` raw frames out of ``total``."""
        need = self.seq_frames + 1
        if total <= need or self.crop == "start":
            return 0
        return int(torch.randint(0, total - need + 1, ()).item())

    def get(self, index: int) -> dict:
        """Item ``index`` (see the class docstring) without the skip-on-failure of ``__getitem__``:
        raises ValueError naming the file when it cannot be read."""
        rec = self.records[index]
        j1, j2, r1, r2 = self._world(rec)
        s = self._window(len(j1))
        e = s + self.seq_frames + 1
        feats, _, _ = pair_features(j1[s:e], j2[s:e], None if r1 is None else r1[s:e],
                                    None if r2 is None else r2[s:e])
        feats, length = fit_length(feats, self.seq_frames, self.pad)
        mask = np.zeros(self.seq_frames, dtype=bool)
        mask[:length] = True
        if self.caption == "random" and len(rec.captions) > 1:
            text = rec.captions[int(torch.randint(0, len(rec.captions), ()).item())]
        else:
            text = rec.captions[0]
        return {"id": rec.id, "caption": text, "features": torch.from_numpy(np.ascontiguousarray(feats)),
                "mask": torch.from_numpy(mask), "length": int(length)}

    def _mark_bad(self, rec: PairRecord, exc: Exception) -> None:
        self._bad.add(rec.id)
        self._reject(rec.id, f"{type(exc).__name__}: {exc}")

    def __getitem__(self, index: int) -> dict:
        n = len(self.records)
        if not -n <= index < n:
            raise IndexError(f"{self.name}: index {index} out of range ({n} sequences)")
        index %= n
        # a file that breaks only when fully read is reported and marked bad, and the next good
        # sequence is served instead (the length stays fixed, so DataLoader workers stay consistent)
        for k in range(n):
            rec = self.records[(index + k) % n]
            if rec.id in self._bad:
                continue
            try:
                return self.get((index + k) % n)
            except _FATAL:
                raise
            except Exception as exc:                                    # noqa: BLE001
                self._mark_bad(rec, exc)
        raise RuntimeError(f"{self.name}: every sequence failed to load; see dataset.rejected")


# ----------------------------------------------------------------------------- InterHuman

def load_interhuman_npy(path, rotations: bool = True):
    """One raw InterHuman person file -> ``(joints [T, 22, 3] y-up metres, rot6d [T, 126] or None)``.

    Reads the positions of the first 22 joints from columns ``[0:66]`` (z-up) and converts them to
    y-up; with ``rotations`` also the 6D rotations of joints 1..21 from ``[186:312]``. Raises
    ValueError naming the file for an unreadable file, a bad shape or non-finite values.
    """
    path = Path(path)
    try:
        raw = np.load(path, allow_pickle=False)
    except Exception as exc:                                            # noqa: BLE001
        raise ValueError(f"{path}: unreadable npy ({type(exc).__name__}: {exc})") from None
    _check_raw_shape(path, raw.shape, rotations)
    raw = np.asarray(raw, dtype=np.float64)
    if not np.all(np.isfinite(raw[:, : NUM_JOINTS * 3])):
        raise ValueError(f"{path}: positions contain NaN or inf")
    joints = F.zup_to_yup(raw[:, : NUM_JOINTS * 3].reshape(-1, NUM_JOINTS, 3))
    rot6d = raw[:, ROT_START:ROT_START + ROT_COLS] if rotations else None
    if rot6d is not None and not np.all(np.isfinite(rot6d)):
        raise ValueError(f"{path}: rotations contain NaN or inf")
    return joints, rot6d


def _check_raw_shape(path, shape, rotations: bool) -> None:
    need = ROT_START + ROT_COLS if rotations else NUM_JOINTS * 3
    if len(shape) != 2 or shape[1] < need:
        raise ValueError(f"{path}: expected a [T, >= {need}] array (InterGen's motions_processed "
                         f"layout), got shape {tuple(shape)}")


class InterHumanDataset(PairDataset):
    """InterHuman pairs, clipped or padded to ``seq_frames`` (default 300) feature frames.

    Arguments:
    - ``root``: the dataset folder (see the module docstring for the layout);
    - ``split``: ``train``/``val``/``test`` (a split file), or ``None`` for every id found in
      ``motions_processed/person1``;
    - ``seq_frames``: feature frames per item (300 as in the paper);
    - ``crop``: ``"start"`` (first window, deterministic) or ``"random"`` (a random window per item,
      for training); ``caption``: ``"first"`` or ``"random"``; ``pad``: ``"edge"`` or ``"zero"``
      (``fit_length``);
    - ``file_rotations``: use the files' SMPL 6D rotations (True, as InterGen) or recompute them from
      the joints with ``features.encode`` (False);
    - ``min_frames``: shorter motions are rejected (InterGen uses 15); ``cache``: keep loaded motions
      in memory.

    At construction every listed id is checked cheaply (files present, npy header readable, shape,
    caption file non-empty); failures go to ``rejected``. ``check()`` reads everything fully.
    """

    name = "interhuman"

    def __init__(self, root, split: str | None = "train", seq_frames: int = 300, *, crop: str = "start",
                 caption: str = "first", pad: str = "edge", file_rotations: bool = True,
                 min_frames: int = 16, cache: bool = False):
        super().__init__(seq_frames, crop=crop, caption=caption, pad=pad, min_frames=min_frames,
                         cache=cache)
        self.root = Path(root)
        self.file_rotations = file_rotations
        motions = self.root / "motions_processed"
        if not (motions / "person1").is_dir():
            raise ValueError(f"interhuman: {motions / 'person1'} is not a folder; root must hold "
                             "motions_processed/person1, motions_processed/person2, annots and split")
        if split is None:
            ids = sorted(p.stem for p in (motions / "person1").glob("*.npy"))
        else:
            ids = read_split(self.root, split)
        ignore = _read_id_list(self.root / "ignore_list.txt") | _read_id_list(self.root / "split" / "ignore_list.txt")
        for ident in ids:
            if ident in ignore:
                continue
            rec = self._scan(ident)
            if rec is not None:
                self.records.append(rec)

    def _scan(self, ident: str) -> PairRecord | None:
        p1 = self.root / "motions_processed" / "person1" / f"{ident}.npy"
        p2 = self.root / "motions_processed" / "person2" / f"{ident}.npy"
        txt = self.root / "annots" / f"{ident}.txt"
        for p in (p1, p2):
            if not p.is_file():
                self._reject(ident, f"missing file {p}")
                return None
        frames = []
        for p in (p1, p2):
            try:
                shape = np.load(p, mmap_mode="r", allow_pickle=False).shape
                _check_raw_shape(p, shape, self.file_rotations)
            except Exception as exc:                                    # noqa: BLE001
                msg = str(exc) if isinstance(exc, ValueError) and str(p) in str(exc) else \
                    f"{p}: unreadable npy ({type(exc).__name__}: {exc})"
                self._reject(ident, msg)
                return None
            frames.append(shape[0])
        if min(frames) < self.min_frames:
            self._reject(ident, f"{min(frames)} frames, fewer than min_frames={self.min_frames}")
            return None
        caps = self._captions(ident, txt)
        if caps is None:
            return None
        return PairRecord(ident, (p1, p2), caps, frames=min(frames))

    def _load_world(self, rec: PairRecord):
        j1, r1 = load_interhuman_npy(rec.paths[0], self.file_rotations)
        j2, r2 = load_interhuman_npy(rec.paths[1], self.file_rotations)
        return j1, j2, r1, r2
