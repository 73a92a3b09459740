"""Checkpoints: a folder with `model.safetensors` (weights, never pickle) and `config.json`.

    <checkpoint>/config.json        {"config": InterCMDMConfig, "extra": {...}}  (extra: training info,
                                     latent scale, losses)
    <checkpoint>/model.safetensors  tensors named "vae.*", "normalizer.*", "dit.*"; the config JSON is
                                     repeated in the safetensors metadata so a mismatched pair is caught.

A VAE-only checkpoint (from `intercmdm train-vae`) holds no "dit.*" tensors. Every failure raises
`CheckpointError` with the file and what is wrong.
"""
from __future__ import annotations

import hashlib
import json
import struct
from pathlib import Path
from typing import BinaryIO

import torch
from safetensors.torch import load_file, save_file

from .config import InterCMDMConfig

BUNDLED_DEMO = Path(__file__).resolve().parent / "checkpoints" / "demo"
WEIGHTS = "model.safetensors"
CONFIG = "config.json"
TUNABLE = ("sampler",)   # config.json sections that may differ from the weights file's stored config


class CheckpointError(ValueError):
    """A missing, corrupt, truncated or mismatched checkpoint."""


def resolve_checkpoint(path: str | Path | None) -> Path:
    """The checkpoint folder for `path` (a folder, or its model.safetensors); None = bundled demo."""
    if path is None or str(path) == "":
        p = BUNDLED_DEMO
        if not (p / WEIGHTS).is_file():
            raise CheckpointError(f"{p}: the bundled demo checkpoint is missing; reinstall the package or "
                                  f"pass --checkpoint")
        return p
    p = Path(path).expanduser()
    if p.is_file() and p.name.endswith(".safetensors"):
        p = p.parent
    if not p.exists():
        raise CheckpointError(f"{p}: no such checkpoint (a folder with {WEIGHTS} and {CONFIG})")
    if not (p / WEIGHTS).is_file():
        raise CheckpointError(f"{p}: missing {WEIGHTS}")
    if not (p / CONFIG).is_file():
        raise CheckpointError(f"{p}: missing {CONFIG}")
    return p


def save_checkpoint(path: str | Path, config: InterCMDMConfig, tensors: dict[str, torch.Tensor],
                    extra: dict | None = None) -> Path:
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    cfg_json = config.to_json()
    payload = {"config": config.to_dict(), "extra": extra or {}}
    clean = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
    tmp = p / (WEIGHTS + ".tmp")
    save_file(clean, str(tmp), metadata={"intercmdm_config": cfg_json})
    tmp.replace(p / WEIGHTS)
    (p / CONFIG).write_text(json.dumps(payload, indent=2, sort_keys=True))
    return p


def read_header(f: BinaryIO, name) -> tuple[dict, int]:
    """The safetensors JSON header read from the binary stream `f` (at its start) and the header's
    length in bytes. `name` labels the errors (CheckpointError, a ValueError)."""
    try:
        raw = f.read(8)
        if len(raw) < 8:
            raise CheckpointError(f"{name}: truncated (no safetensors header)")
        n = struct.unpack("<Q", raw)[0]
        if n > 100_000_000:
            raise CheckpointError(f"{name}: corrupt safetensors header")
        head = f.read(n)
        if len(head) < n:
            raise CheckpointError(f"{name}: truncated header")
        return json.loads(head), n
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{name}: corrupt safetensors file ({exc})") from None


def _header(file: Path) -> tuple[dict, int]:
    """The safetensors JSON header of `file` and its length in bytes."""
    try:
        with open(file, "rb") as f:
            return read_header(f, file)
    except OSError as exc:
        raise CheckpointError(f"{file}: corrupt safetensors file ({exc})") from None


def load_checkpoint(path: str | Path | None) -> tuple[InterCMDMConfig, dict[str, torch.Tensor], dict, Path]:
    """-> (config, tensors, extra, folder). Validates everything it can before returning."""
    folder = resolve_checkpoint(path)
    wfile, cfile = folder / WEIGHTS, folder / CONFIG
    try:
        payload = json.loads(cfile.read_text())
        config = InterCMDMConfig.from_dict(payload["config"])
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{cfile}: not a valid InterCMDM config ({exc})") from None
    header, n = _header(wfile)
    size = wfile.stat().st_size
    end = max((v["data_offsets"][1] for k, v in header.items() if k != "__metadata__"), default=0)
    if 8 + n + end > size:
        raise CheckpointError(f"{wfile}: truncated ({size} bytes, the header promises {8 + n + end})")
    meta = header.get("__metadata__", {}) or {}
    if "intercmdm_config" in meta:
        # the weights' own config guards against a config.json of another model; the sampler's
        # settings (steps, CFG scale, window, draws) are defaults of inference, not of the weights,
        # and config.json may retune them without rewriting the weights file
        def fixed(c: InterCMDMConfig) -> dict:
            return {k: v for k, v in c.to_dict().items() if k not in TUNABLE}
        if fixed(InterCMDMConfig.from_json(meta["intercmdm_config"])) != fixed(config):
            raise CheckpointError(f"{folder}: {CONFIG} does not match the config stored in {WEIGHTS} "
                                  f"(outside its {', '.join(TUNABLE)} section)")
    try:
        tensors = load_file(str(wfile))
    except Exception as exc:  # safetensors raises its own error types
        raise CheckpointError(f"{wfile}: corrupt weights ({exc})") from None
    return config, tensors, payload.get("extra", {}), folder


def load_module_state(module: torch.nn.Module, tensors: dict[str, torch.Tensor], prefix: str, file) -> None:
    """Load `prefix.*` tensors into module strictly, with a message naming the file and the keys."""
    sub = {k[len(prefix) + 1:]: v for k, v in tensors.items() if k.startswith(prefix + ".")}
    if not sub:
        raise CheckpointError(f"{file}: holds no '{prefix}' weights")
    own = module.state_dict()
    missing = sorted(set(own) - set(sub))
    unexpected = sorted(set(sub) - set(own))
    if missing or unexpected:
        raise CheckpointError(f"{file}: '{prefix}' weights do not match the config "
                              f"(missing {missing[:5]}, unexpected {unexpected[:5]})")
    bad = [k for k in own if own[k].shape != sub[k].shape]
    if bad:
        k = bad[0]
        raise CheckpointError(f"{file}: '{prefix}.{k}' has shape {tuple(sub[k].shape)}, the config needs "
                              f"{tuple(own[k].shape)}")
    module.load_state_dict(sub, strict=True)


def prefixed(module: torch.nn.Module, prefix: str) -> dict[str, torch.Tensor]:
    return {f"{prefix}.{k}": v for k, v in module.state_dict().items()}


def model_id(folder: Path) -> str:
    """A short identity of a checkpoint: a hash of its config and of all its weights (a hash of the
    weights' first 64 KB gave two checkpoints that differ only in the VAE decoder the same id, and so
    let a take made with one be extended with the other). About 50 ms for the 32 MB demo checkpoint."""
    h = hashlib.sha1()
    h.update((folder / CONFIG).read_bytes())
    with open(folder / WEIGHTS, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def replace_weights(base, donor, prefix: str, out, extra: dict | None = None, blend: float = 1.0) -> Path:
    """Write to `out` the checkpoint `base` with its `prefix.*` weights taken from `donor` (e.g. a VAE
    whose decoder was fine-tuned on the same latents, into a full checkpoint). The two configs'
    `prefix` sections must agree and the donor must hold exactly the same `prefix` tensors, with the
    same shapes. `extra` entries are added to base's extra. `blend` < 1 writes the weighted mean
    `(1 - blend) * base + blend * donor` of every floating-point `prefix` tensor instead (the average
    of two fine-tunes of one model; integer tensors are the donor's); 1 is the plain replacement."""
    if not 0.0 <= blend <= 1.0:
        raise ValueError(f"replace_weights: blend must lie in [0, 1], got {blend}")
    cfg, tensors, bextra, bfolder = load_checkpoint(base)
    dcfg, dtensors, _, dfolder = load_checkpoint(donor)
    if getattr(cfg, prefix, None) is None:
        raise CheckpointError(f"replace_weights: the config has no '{prefix}' section")
    if getattr(cfg, prefix) != getattr(dcfg, prefix):
        raise CheckpointError(f"{dfolder}: its '{prefix}' config differs from that of {bfolder}")
    own = {k for k in tensors if k.startswith(prefix + ".")}
    new = {k for k in dtensors if k.startswith(prefix + ".")}
    if not own or own != new:
        raise CheckpointError(f"{dfolder}: its '{prefix}' weights do not match those of {bfolder} "
                              f"(missing {sorted(own - new)[:5]}, unexpected {sorted(new - own)[:5]})")
    bad = [k for k in own if tensors[k].shape != dtensors[k].shape]
    if bad:
        raise CheckpointError(f"{dfolder}: '{bad[0]}' has shape {tuple(dtensors[bad[0]].shape)}, "
                              f"{bfolder} has {tuple(tensors[bad[0]].shape)}")
    def mixed(k):
        a, b = tensors[k], dtensors[k]
        if blend == 1.0 or not b.is_floating_point():
            return b
        return ((1.0 - blend) * a.double() + blend * b.double()).to(b.dtype)
    tensors.update({k: mixed(k) for k in own})
    return save_checkpoint(out, cfg, tensors, {**bextra, **(extra or {})})
