"""Inter-X loader, for the dataset's published layout.

Layout (``root`` is the unzipped ``Inter-X_Dataset`` folder; unzip ``motions.zip`` and ``texts.zip``
into it):

    root/motions/<id>/P1.npz, P2.npz   SMPL-X parameters at 120 fps: root_orient [T, 3],
                                       pose_body [T, 63] (or [T, 21, 3]), pose_lhand, pose_rhand,
                                       trans [T, 3], betas, gender
    root/texts/<id>.txt                captions, one per line
    root/splits/train.txt | val.txt | test.txt | all.txt   ids (``GgggTtttAaaaRrrr``), one per line

Inter-X's SMPL-X data are already **y-up** (its own preprocessing floors along y and keeps the axes),
metres. Frames are decimated from 120 to 30 fps (every 4th frame, as Inter-X's ``1_prepare_data.py``
does), and sequences are clipped or padded to ``seq_frames`` (default 156) feature frames.

Joints. The 22 body joints come from the SMPL-X body model: its first 22 joints are the SMPL-22
joints in ``skeleton.JOINT_NAMES`` order. Following Inter-X's own processing, the neutral model is
used and the shape (``betas``) and gender are ignored unless ``use_betas=True``. This needs

    pip install smplx
    SMPL-X model files from https://smpl-x.is.tue.mpg.de/ (register, download "SMPL-X v1.1",
    and pass the folder holding SMPLX_NEUTRAL.npz, or the file itself, as smplx_model_path)

``smplx`` is imported only inside ``smplx_joints``. A file may instead carry pre-extracted joints:
an array ``joints`` ``[T, J >= 22, 3]`` (metres, y-up; the first 22 are used) at the rate given by
its optional scalar ``fps`` (default: the raw 120 fps). Such files need neither smplx nor a model.

Rotations. With ``file_rotations=True`` (default) the 6D part of the features comes from the files'
``pose_body`` (SMPL-X local rotations of joints 1..21, the same joints as SMPL-22); files without
``pose_body`` (or ``file_rotations=False``) get the rotations ``features.encode`` computes. In a
file with pre-extracted ``joints``, ``pose_body`` must be at the same rate as the joints.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..motion import rotations as rot
from ..motion.skeleton import NUM_JOINTS
from .interhuman import PairDataset, PairRecord, read_split

__all__ = ["InterXDataset", "load_interx_person", "smplx_joints", "axis_angle_to_rot6d",
           "RAW_FPS", "SMPLX_INSTRUCTIONS"]

RAW_FPS = 120
FPS = 30
SMPLX_INSTRUCTIONS = (
    "Inter-X motions are SMPL-X parameters; turning them into joints needs the SMPL-X body model: "
    "`pip install smplx` and download the SMPL-X model files from https://smpl-x.is.tue.mpg.de/ "
    "(register, 'SMPL-X v1.1'), then pass the folder that holds SMPLX_NEUTRAL.npz (or the file) as "
    "smplx_model_path. Alternatively store pre-extracted joints in each npz as an array 'joints' "
    "[T, >=22, 3] (metres, y-up) with an optional 'fps'."
)
_PARAM_KEYS = ("root_orient", "pose_body", "trans")


# ----------------------------------------------------------------------------- rotations

def axis_angle_to_rot6d(aa) -> np.ndarray:
    """Axis-angle ``[..., 3]`` (radians, SMPL-X's pose format) -> 6D ``[..., 6]`` (first two columns
    of the rotation matrix, as ``rotations.matrix_to_rot6d``)."""
    aa = np.asarray(aa, dtype=np.float64)
    angle = np.linalg.norm(aa, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(a/2)/a -> 1/2 as a -> 0
    scale = np.where(angle > 1e-8, np.sin(half) / np.maximum(angle, 1e-12), 0.5 - angle ** 2 / 48.0)
    q = np.concatenate([np.cos(half), aa * scale], axis=-1)
    return rot.matrix_to_rot6d(rot.quat_to_matrix(q))


# ----------------------------------------------------------------------------- SMPL-X

_MODELS: dict = {}


def _resolve_model_file(model_path) -> Path:
    p = Path(model_path).expanduser()
    if p.is_file():
        return p
    if p.is_dir():
        for folder in (p, p / "smplx"):
            for name in ("SMPLX_NEUTRAL.npz", "SMPLX_NEUTRAL.pkl"):
                if (folder / name).is_file():
                    return folder / name
    raise ValueError(f"smplx_model_path={str(model_path)!r}: no SMPLX_NEUTRAL.npz/.pkl there. "
                     + SMPLX_INSTRUCTIONS)


def smplx_joints(params: dict, model_path, *, use_betas: bool = False, device: str = "cpu",
                 chunk: int = 1024) -> np.ndarray:
    """The 22 SMPL-22 body joints ``[T, 22, 3]`` (metres, the parameters' frame) of SMPL-X parameters.

    ``params``: ``root_orient [T, 3]``, ``pose_body [T, 63]`` or ``[T, 21, 3]``, ``trans [T, 3]``,
    optional ``betas`` (``[10+]`` or ``[1, 10+]``, used only with ``use_betas``). Hands, jaw and eyes
    do not move the 22 body joints and are left at rest. Imports ``smplx`` here only.
    """
    try:
        import smplx  # noqa: F401 - optional dependency
    except ImportError:
        raise ImportError("the `smplx` package is not installed. " + SMPLX_INSTRUCTIONS) from None
    import torch

    model_file = _resolve_model_file(model_path)
    key = (str(model_file), device)
    if key not in _MODELS:
        _MODELS[key] = smplx.create(str(model_file), model_type="smplx", gender="neutral",
                                    use_pca=False, num_betas=10, batch_size=1,
                                    ext=model_file.suffix.lstrip(".") or "npz").to(device).eval()
    model = _MODELS[key]
    root = np.asarray(params["root_orient"], dtype=np.float32).reshape(-1, 3)
    t = root.shape[0]
    body = np.asarray(params["pose_body"], dtype=np.float32).reshape(t, -1)[:, :63]
    trans = np.asarray(params["trans"], dtype=np.float32).reshape(t, 3)
    betas = np.zeros((1, 10), dtype=np.float32)
    if use_betas and params.get("betas") is not None:
        b = np.asarray(params["betas"], dtype=np.float32).reshape(-1)[:10]
        betas[0, : b.shape[0]] = b
    out = []
    with torch.no_grad():
        for s in range(0, t, chunk):
            n = min(chunk, t - s)
            z = lambda k: torch.zeros(n, k, device=device)          # noqa: E731
            res = model(global_orient=torch.from_numpy(root[s:s + n]).to(device),
                        body_pose=torch.from_numpy(body[s:s + n]).to(device),
                        transl=torch.from_numpy(trans[s:s + n]).to(device),
                        betas=torch.from_numpy(betas).to(device).expand(n, 10),
                        left_hand_pose=z(45), right_hand_pose=z(45), jaw_pose=z(3), leye_pose=z(3),
                        reye_pose=z(3), expression=z(model.num_expression_coeffs))
            out.append(res.joints[:, :NUM_JOINTS].cpu().numpy())
    return np.concatenate(out).astype(np.float64)


# ----------------------------------------------------------------------------- one file

def _decimate(n_raw: int, fps: float, path) -> int:
    step = fps / FPS
    if step < 1 or abs(step - round(step)) > 1e-6:
        raise ValueError(f"{path}: {fps} fps is not an integer multiple of {FPS} fps")
    return int(round(step))


_KEYS = ("joints", "fps") + _PARAM_KEYS + ("betas",)


def _read_npz(path: Path) -> dict:
    """The numeric arrays this loader uses (never unpickles; other members, e.g. ``gender``, are not
    read)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {}
            for k in _KEYS:
                if k in z.files:
                    try:
                        data[k] = z[k]
                    except ValueError:
                        if k in ("fps", "betas"):        # optional: ignore an odd encoding
                            continue
                        raise
            return data
    except Exception as exc:                                            # noqa: BLE001
        raise ValueError(f"{path}: unreadable npz ({type(exc).__name__}: {exc})") from None


def load_interx_person(path, smplx_model_path=None, *, file_rotations: bool = True,
                       use_betas: bool = False, raw_fps: float = RAW_FPS):
    """One Inter-X person file -> ``(joints [T, 22, 3] metres y-up 30 fps, rot6d [T, 126] or None)``.

    Uses the file's ``joints`` array when present (at its ``fps``, default ``raw_fps``), otherwise the
    SMPL-X parameters with the model at ``smplx_model_path``. Frames are decimated to 30 fps.
    Raises ValueError naming the file when it is unreadable or lacks what is needed.
    """
    path = Path(path)
    data = _read_npz(path)
    fps = float(np.asarray(data["fps"]).reshape(-1)[0]) if "fps" in data else float(raw_fps)
    rot6d = None
    if "joints" in data:
        joints = np.asarray(data["joints"], dtype=np.float64)
        if joints.ndim != 3 or joints.shape[1] < NUM_JOINTS or joints.shape[2] != 3:
            raise ValueError(f"{path}: 'joints' must be [T, >= {NUM_JOINTS}, 3], got {joints.shape}")
        step = _decimate(len(joints), fps, path)
        joints = joints[::step, :NUM_JOINTS]
    else:
        missing = [k for k in _PARAM_KEYS if k not in data]
        if missing:
            raise ValueError(f"{path}: neither 'joints' nor the SMPL-X parameters (missing {missing})")
        if smplx_model_path is None:
            raise ValueError(f"{path}: holds SMPL-X parameters but smplx_model_path is None. "
                             + SMPLX_INSTRUCTIONS)
        step = _decimate(len(data["root_orient"]), fps, path)
        params = {k: np.asarray(data[k])[::step] for k in _PARAM_KEYS}
        params["betas"] = data.get("betas")
        joints = smplx_joints(params, smplx_model_path, use_betas=use_betas)
    if file_rotations and "pose_body" in data:
        pb = np.asarray(data["pose_body"], dtype=np.float64)
        pb = pb.reshape(pb.shape[0], -1)
        if pb.shape[1] < 63:
            raise ValueError(f"{path}: 'pose_body' must be [T, 63] or [T, 21, 3], got {data['pose_body'].shape}")
        pb = pb[::step, :63].reshape(-1, NUM_JOINTS - 1, 3)
        rot6d = axis_angle_to_rot6d(pb).reshape(len(pb), -1)
        t = min(len(rot6d), len(joints))
        joints, rot6d = joints[:t], rot6d[:t]
    if not np.all(np.isfinite(joints)) or (rot6d is not None and not np.all(np.isfinite(rot6d))):
        raise ValueError(f"{path}: motion contains NaN or inf")
    return joints, rot6d


# ----------------------------------------------------------------------------- dataset

class InterXDataset(PairDataset):
    """Inter-X pairs at 30 fps, clipped or padded to ``seq_frames`` (default 156) feature frames.

    Arguments as ``InterHumanDataset`` (``crop``, ``caption``, ``pad``, ``file_rotations``,
    ``min_frames``, ``cache``), plus:
    - ``split``: a split file of ``root/splits`` (``train``/``val``/``test``/``all``), or ``None``
      for every folder of ``root/motions``;
    - ``smplx_model_path``: the SMPL-X model (folder or ``SMPLX_NEUTRAL.npz``); needed unless every
      file carries ``joints``; ``use_betas``: use each person's shape (Inter-X's processing does not);
    - ``raw_fps``: rate of the files (120).

    Construction checks each id cheaply (both npz files open, the needed arrays are listed, the
    captions exist); failures go to ``rejected``. A dataset of SMPL-X parameter files without
    ``smplx_model_path`` raises ValueError at once (with what to install and download).
    """

    name = "interx"

    def __init__(self, root, split: str | None = "train", seq_frames: int = 156, *,
                 smplx_model_path=None, crop: str = "start", caption: str = "first", pad: str = "edge",
                 file_rotations: bool = True, use_betas: bool = False, raw_fps: float = RAW_FPS,
                 min_frames: int = 16, cache: bool = False):
        super().__init__(seq_frames, crop=crop, caption=caption, pad=pad, min_frames=min_frames,
                         cache=cache)
        self.root = Path(root)
        self.smplx_model_path = smplx_model_path
        self.file_rotations = file_rotations
        self.use_betas = use_betas
        self.raw_fps = float(raw_fps)
        motions = self.root / "motions"
        if not motions.is_dir():
            hint = " (unzip motions.zip there)" if (self.root / "motions.zip").is_file() else ""
            raise ValueError(f"interx: {motions} is not a folder{hint}; root must hold motions/<id>/P1.npz, "
                             "P2.npz, texts/<id>.txt and splits/")
        if split is None:
            ids = sorted(p.name for p in motions.iterdir() if p.is_dir())
        else:
            ids = read_split(self.root, split, folders=("splits", "split", ""))
        needs_model = []
        for ident in ids:
            rec = self._scan(ident)
            if rec is not None:
                self.records.append(rec)
                if rec.extra.get("needs_smplx"):
                    needs_model.append(ident)
        if needs_model and smplx_model_path is None:
            raise ValueError(f"interx: {len(needs_model)} sequences (e.g. {needs_model[0]}) hold SMPL-X "
                             "parameters but smplx_model_path is None. " + SMPLX_INSTRUCTIONS)
        if needs_model:
            _resolve_model_file(smplx_model_path)      # a wrong path fails here, once, not per file

    def _scan(self, ident: str) -> PairRecord | None:
        folder = self.root / "motions" / ident
        paths = (folder / "P1.npz", folder / "P2.npz")
        txt = self.root / "texts" / f"{ident}.txt"
        needs = False
        frames = []
        for p in paths:
            if not p.is_file():
                self._reject(ident, f"missing file {p}")
                return None
            try:
                data = _read_npz(p)
                if "joints" in data:
                    n = data["joints"].shape[0]
                    fps = float(np.asarray(data["fps"]).reshape(-1)[0]) if "fps" in data else self.raw_fps
                elif all(k in data for k in _PARAM_KEYS):
                    n = data["root_orient"].shape[0]
                    fps = self.raw_fps
                    needs = True
                else:
                    raise ValueError(f"{p}: neither 'joints' nor the SMPL-X parameters {list(_PARAM_KEYS)}")
                _decimate(n, fps, p)
            except ValueError as exc:
                self._reject(ident, str(exc))
                return None
            frames.append(len(range(0, n, max(1, int(round(fps / FPS))))))
        if min(frames) < self.min_frames:
            self._reject(ident, f"{min(frames)} frames at 30 fps, fewer than min_frames={self.min_frames}")
            return None
        caps = self._captions(ident, txt)
        if caps is None:
            return None
        return PairRecord(ident, paths, caps, frames=min(frames), extra={"needs_smplx": needs})

    def _load_world(self, rec: PairRecord):
        kw = dict(file_rotations=self.file_rotations, use_betas=self.use_betas, raw_fps=self.raw_fps)
        j1, r1 = load_interx_person(rec.paths[0], self.smplx_model_path, **kw)
        j2, r2 = load_interx_person(rec.paths[1], self.smplx_model_path, **kw)
        if (r1 is None) != (r2 is None):          # one file without pose_body: use ours for both
            r1 = r2 = None
        return j1, j2, r1, r2
