"""InterGen's InterCLIP evaluator, rebuilt in plain PyTorch, for `intercmdm eval t2m`.

FID, R-precision, MM Dist, Diversity and MultiModality on InterHuman are computed in the embedding
space of the contrastive text/motion model that InterGen released ("InterCLIP", also used unchanged by
InterMask and the InterCMDM paper). Numbers from any other evaluator, or from this architecture with
random weights, are not comparable with published results and must not be reported as results:
`evaluate_t2m` therefore refuses to run without the released checkpoint.

Where to get the checkpoint (nothing is downloaded at run time): InterGen's repository
(https://github.com/tr3e/InterGen) ships `prepare/download_evaluation_model.sh`, which fetches the
released evaluation model from Google Drive (`gdown https://drive.google.com/uc?id=1sYOJEdbB8hDI5pY1-X960njdFD2WcwFq`)
into `eval_model/interclip.ckpt`; InterGen's `tools/eval.py` loads it from there (see the Evaluation
section of its README). InterMask's `prepare/download_evaluator.sh` places the same evaluator in
`checkpoints/eval_model/interclip.ckpt`. Pass that file's path to `InterCLIPEvaluator.from_checkpoint`
(or `--evaluator` of `intercmdm eval t2m`). The checkpoint is a PyTorch Lightning pickle; it is opened
with `torch.load(weights_only=True)`, and only if that refuses, and you trust the file, with
`allow_pickle=True`. `InterCLIPEvaluator.save_safetensors` converts it once to safetensors.

The text side needs CLIP's BPE vocabulary `bpe_simple_vocab_16e6.txt.gz` (the checkpoint holds CLIP
ViT-L/14@336px's token and position embeddings, not the tokenizer). It ships inside the `clip`
package (`pip install git+https://github.com/openai/CLIP.git`) and `open_clip_torch`; if one of them is
installed it is found automatically, otherwise pass `bpe_path=` or set `INTERCMDM_CLIP_BPE`.
`ClipBPETokenizer` re-implements `clip.tokenize(texts, truncate=True)` (uses `ftfy` when installed;
without it, only mojibake repair is skipped, which plain captions never need).

Architecture, as read from the public code (InterGen `datasets/evaluator_models.py`, `models/nets.py`
`MotionEncoder`, `models/utils.py` `PositionalEncoding`, `configs/eval_model.yaml`; InterMask
`models/evaluator/evaluator_models.py` is identical):

- Motion: input `[B, T, 2*262]` InterHuman features of person 1 then person 2, *not* normalised
  (InterGen de-normalises generated motions and reads the ground truth raw). The last 4 features of
  each person (foot contacts) are dropped -> `2*258`; `Linear(516, 1024)`; a learned query token is
  prepended; sinusoidal positions (a `pe` buffer of 2000 x 1024, position 0 = query token); an 8-layer
  post-norm `nn.TransformerEncoder` (d 1024, 8 heads, FFN 2048, GELU, batch_first) with a key padding
  mask from the motion lengths; `LayerNorm`; `Linear(1024, 512)` on the query token.
- Text: CLIP BPE tokens (77, `[SOT] ... [EOT] 0 0 ...`), CLIP's token embedding (49408 x 768) plus
  its positional embedding (77 x 768); an 8-layer post-norm `nn.TransformerEncoder` (d 768, 8 heads,
  FFN 2048, GELU) with *no* mask; `LayerNorm`; the state at the EOT token (`argmax` of the ids);
  `Linear(768, 512)`.
- Both embeddings are L2-normalised and multiplied by the learned `latent_scale`.

The state-dict keys are InterGen's (`motion_encoder.*`, `token_embedding.weight`,
`positional_embedding`, `latent_scale`, `textTransEncoder.*`, `text_ln.*`, `out.*`; Lightning's `model.`
prefix is stripped). Widths, depths, vocabulary and context length are read from the tensor shapes;
only the head counts (8 and 8 in the release) cannot be and are arguments.

Not verified here (no checkpoint on this machine): that the released file loads with
`weights_only=True`, and numerical agreement with InterGen's code on real data.
"""
from __future__ import annotations

import gzip
import html
import importlib.util
import math
import os
import re
from functools import lru_cache
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn

from . import metrics as _metrics

FEATURES_PER_PERSON = 262       # InterHuman features (SPEC section 2); the evaluator drops the last 4
CONTACT_FEATURES = 4
CLIP_BPE_NAME = "bpe_simple_vocab_16e6.txt.gz"
GET_CHECKPOINT_HELP = (
    "Get InterGen's released evaluator (InterCLIP, eval_model/interclip.ckpt) with InterGen's "
    "prepare/download_evaluation_model.sh (https://github.com/tr3e/InterGen) and pass its path.")


# ================================================================================================
# CLIP BPE tokenizer (re-implementation of OpenAI CLIP's simple_tokenizer + clip.tokenize)
# ================================================================================================
@lru_cache()
def _bytes_to_unicode() -> dict[int, str]:
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + \
        list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, (chr(c) for c in cs)))


def _get_pairs(word: tuple[str, ...]) -> set[tuple[str, str]]:
    return {(a, b) for a, b in zip(word[:-1], word[1:])}


class ClipBPETokenizer:
    """CLIP's byte-level BPE tokenizer, equivalent to `clip.tokenize(texts, truncate=True)`.

    Args:
        bpe_path: CLIP's `bpe_simple_vocab_16e6.txt.gz` (a header line, then one merge per line).
        context_length: token count per text (77).
    Call: `tokenizer(texts) -> LongTensor [N, context_length]`: `[SOT] bpe... [EOT]` then zeros; a
    text longer than the context is cut and its last kept token replaced by `[EOT]`.
    """

    def __init__(self, bpe_path: str | Path, context_length: int = 77):
        path = Path(bpe_path)
        if not path.is_file():
            raise FileNotFoundError(f"bpe_path: CLIP BPE vocabulary {str(path)!r} does not exist")
        try:
            import regex
        except ImportError as exc:  # pragma: no cover - regex comes with transformers
            raise ImportError("ClipBPETokenizer needs the 'regex' package") from exc
        try:
            with gzip.open(path, "rt", encoding="utf-8") as f:
                lines = f.read().split("\n")
        except (OSError, EOFError, UnicodeDecodeError) as exc:
            raise ValueError(f"bpe_path: {str(path)!r} is not a gzip'ed CLIP BPE merges file: {exc}") from exc
        merges = [tuple(m.split()) for m in lines[1: 49152 - 256 - 2 + 1] if m.strip()]
        if not merges or any(len(m) != 2 for m in merges):
            raise ValueError(f"bpe_path: {str(path)!r} holds no valid BPE merges")
        self.byte_encoder = _bytes_to_unicode()
        vocab = list(self.byte_encoder.values())
        vocab = vocab + [v + "</w>" for v in vocab]
        vocab.extend("".join(m) for m in merges)
        vocab.extend(["<|startoftext|>", "<|endoftext|>"])
        self.encoder = dict(zip(vocab, range(len(vocab))))
        self.bpe_ranks = dict(zip(merges, range(len(merges))))
        self.sot = self.encoder["<|startoftext|>"]
        self.eot = self.encoder["<|endoftext|>"]
        self.vocab_size = len(vocab)
        self.context_length = int(context_length)
        self._cache = {"<|startoftext|>": "<|startoftext|>", "<|endoftext|>": "<|endoftext|>"}
        self._pat = regex.compile(r"""<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|"""
                                  r"""[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+""", regex.IGNORECASE)
        try:
            import ftfy
            self._fix = ftfy.fix_text
        except ImportError:
            self._fix = lambda s: s

    def _bpe(self, token: str) -> str:
        if token in self._cache:
            return self._cache[token]
        word = tuple(token[:-1]) + (token[-1] + "</w>",)
        pairs = _get_pairs(word)
        if not pairs:
            return token + "</w>"
        while True:
            bigram = min(pairs, key=lambda p: self.bpe_ranks.get(p, float("inf")))
            if bigram not in self.bpe_ranks:
                break
            first, second = bigram
            new_word: list[str] = []
            i = 0
            while i < len(word):
                try:
                    j = word.index(first, i)
                except ValueError:
                    new_word.extend(word[i:])
                    break
                new_word.extend(word[i:j])
                i = j
                if word[i] == first and i < len(word) - 1 and word[i + 1] == second:
                    new_word.append(first + second)
                    i += 2
                else:
                    new_word.append(word[i])
                    i += 1
            word = tuple(new_word)
            if len(word) == 1:
                break
            pairs = _get_pairs(word)
        out = " ".join(word)
        self._cache[token] = out
        return out

    def encode(self, text: str) -> list[int]:
        """BPE ids of one text, without SOT/EOT (cleaned, whitespace-collapsed, lower-cased)."""
        text = html.unescape(html.unescape(self._fix(text))).strip()
        text = re.sub(r"\s+", " ", text).strip().lower()
        ids: list[int] = []
        for token in self._pat.findall(text):
            token = "".join(self.byte_encoder[b] for b in token.encode("utf-8"))
            ids.extend(self.encoder[t] for t in self._bpe(token).split(" "))
        return ids

    def __call__(self, texts: Sequence[str]) -> torch.Tensor:
        out = torch.zeros(len(texts), self.context_length, dtype=torch.long)
        for i, t in enumerate(texts):
            ids = [self.sot] + self.encode(t) + [self.eot]
            if len(ids) > self.context_length:
                ids = ids[: self.context_length]
                ids[-1] = self.eot
            out[i, : len(ids)] = torch.tensor(ids, dtype=torch.long)
        return out


def find_clip_bpe() -> Path | None:
    """CLIP's BPE file: `$INTERCMDM_CLIP_BPE`, else inside an installed `clip` or `open_clip`
    package (found without importing them), else None."""
    env = os.environ.get("INTERCMDM_CLIP_BPE")
    if env:
        return Path(env)
    for pkg in ("clip", "open_clip"):
        try:
            spec = importlib.util.find_spec(pkg)
        except (ImportError, ValueError):
            spec = None
        if spec is not None and spec.origin:
            cand = Path(spec.origin).parent / CLIP_BPE_NAME
            if cand.is_file():
                return cand
    return None


# ================================================================================================
# The network (module and parameter names follow InterGen, so that state-dict keys match)
# ================================================================================================
class _PositionalEncoding(nn.Module):
    """InterGen `models/utils.py` PositionalEncoding: sin at even, cos at odd channels; `pe` buffer."""

    def __init__(self, d_model: int, dropout: float = 0.0, max_len: int = 5000):
        super().__init__()
        self.dropout = nn.Dropout(p=dropout)
        pe = torch.zeros(max_len, d_model)
        position = torch.arange(0, max_len, dtype=torch.float).unsqueeze(1)
        div_term = torch.exp(torch.arange(0, d_model, 2).float() * (-math.log(10000.0) / d_model))
        pe[:, 0::2] = torch.sin(position * div_term)
        pe[:, 1::2] = torch.cos(position * div_term)
        self.register_buffer("pe", pe)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(x + self.pe[: x.shape[1]].unsqueeze(0))


def _encoder(d: int, heads: int, ff: int, layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(d_model=d, nhead=heads, dim_feedforward=ff, dropout=0.1,
                                       activation="gelu", batch_first=True)
    return nn.TransformerEncoder(layer, num_layers=layers, enable_nested_tensor=False)


class InterCLIPMotionEncoder(nn.Module):
    """InterGen `MotionEncoder`: features `[B, T, 2*(input_dim+4)]` + valid mask `[B, T]` -> `[B, out_dim]`."""

    def __init__(self, input_dim: int = 258, latent_dim: int = 1024, ff_size: int = 2048,
                 num_layers: int = 8, num_heads: int = 8, out_dim: int = 512, max_len: int = 2000):
        super().__init__()
        self.input_dim = input_dim
        self.query_token = nn.Parameter(torch.randn(1, latent_dim))
        self.embed_motion = nn.Linear(input_dim * 2, latent_dim)
        self.sequence_pos_encoder = _PositionalEncoding(latent_dim, 0.1, max_len=max_len)
        self.transformer = _encoder(latent_dim, num_heads, ff_size, num_layers)
        self.out_ln = nn.LayerNorm(latent_dim)
        self.out = nn.Linear(latent_dim, out_dim)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        b, t, _ = x.shape
        x = x.reshape(b, t, 2, -1)[..., :-CONTACT_FEATURES].reshape(b, t, -1)
        emb = torch.cat([self.query_token.expand(b, -1)[:, None], self.embed_motion(x)], dim=1)
        valid = torch.cat([torch.ones(b, 1, dtype=torch.bool, device=x.device), valid], dim=1)
        h = self.transformer(self.sequence_pos_encoder(emb), src_key_padding_mask=~valid)
        return self.out(self.out_ln(h)[:, 0])


class InterCLIPEvaluator(nn.Module):
    """InterGen's InterCLIP text/motion evaluator (see the module docstring for the architecture).

    Build it with `from_checkpoint(path)`; a directly constructed instance has random weights
    (`checkpoint_path is None`) and is only good for tests of the plumbing.
    Always frozen and in eval mode.
    """

    def __init__(self, *, input_dim: int = 258, latent_dim: int = 1024, ff_size: int = 2048,
                 num_layers: int = 8, num_heads: int = 8, embed_dim: int = 512, pe_len: int = 2000,
                 vocab_size: int = 49408, context_length: int = 77, text_width: int = 768,
                 text_ff_size: int = 2048, text_layers: int = 8, text_heads: int = 8,
                 tokenizer: Callable[[Sequence[str]], torch.Tensor] | None = None):
        super().__init__()
        self.motion_encoder = InterCLIPMotionEncoder(input_dim, latent_dim, ff_size, num_layers,
                                                     num_heads, embed_dim, pe_len)
        self.token_embedding = nn.Embedding(vocab_size, text_width)
        self.positional_embedding = nn.Parameter(torch.empty(context_length, text_width).normal_(std=0.01))
        self.latent_scale = nn.Parameter(torch.ones(1))
        self.textTransEncoder = _encoder(text_width, text_heads, text_ff_size, text_layers)
        self.text_ln = nn.LayerNorm(text_width)
        self.out = nn.Linear(text_width, embed_dim)
        self.input_dim = input_dim
        self.context_length = context_length
        self.vocab_size = vocab_size
        self.embed_dim = embed_dim
        self.tokenizer = tokenizer
        self.checkpoint_path: Path | None = None
        self._freeze()

    def _freeze(self) -> None:
        for p in self.parameters():
            p.requires_grad_(False)
        super().train(False)

    def train(self, mode: bool = True) -> "InterCLIPEvaluator":
        """No-op: the evaluator always stays in eval mode."""
        return super().train(False)

    @property
    def device(self) -> torch.device:
        return self.latent_scale.device

    # --- checkpoint ----------------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, path: str | Path, *, tokenizer: Callable | None = None,
                        bpe_path: str | Path | None = None, num_heads: int = 8, text_heads: int = 8,
                        device: str | torch.device = "cpu", allow_pickle: bool = False) -> "InterCLIPEvaluator":
        """Load InterGen's released `interclip.ckpt` (a Lightning checkpoint with `state_dict`), a plain
        state dict saved with torch.save, or a `.safetensors` file from `save_safetensors`.

        Args:
            path: the checkpoint file.
            tokenizer: callable `texts -> LongTensor [N, context_length]` of CLIP ids; default:
                `ClipBPETokenizer(bpe_path or find_clip_bpe())` (only needed for `encode_text`).
            num_heads, text_heads: attention heads of the motion / text transformers (8 / 8 in the
                release; they cannot be read from the weights).
            allow_pickle: let `torch.load` unpickle arbitrary objects; only for a file you trust.
        Raises:
            FileNotFoundError: `path` does not exist.
            ValueError: unreadable file, or its keys / shapes are not InterCLIP's (the message names the
                file and the missing, unexpected or mis-shaped keys).
        """
        path = Path(path)
        state = _read_state_dict(path, allow_pickle)
        hp = _infer_hparams(state, path)
        with torch.device("meta"):
            model = cls(**hp, num_heads=num_heads, text_heads=text_heads)
        _check_keys(model.state_dict(), state, path)
        try:
            model.load_state_dict(state, strict=True, assign=True)
        except RuntimeError as exc:  # pragma: no cover - keys and shapes were checked above
            raise ValueError(f"{path}: not an InterCLIP evaluator checkpoint: {exc}") from exc
        model._freeze()
        model = model.to(device)
        model.checkpoint_path = path
        if tokenizer is None:
            bpe = Path(bpe_path) if bpe_path is not None else find_clip_bpe()
            if bpe is not None:
                tokenizer = ClipBPETokenizer(bpe, model.context_length)
        model.set_tokenizer(tokenizer)
        return model

    def set_tokenizer(self, tokenizer: Callable | None) -> None:
        """Attach the CLIP tokenizer used by `encode_text` (a `ClipBPETokenizer` must match the vocabulary)."""
        size = getattr(tokenizer, "vocab_size", None)
        if isinstance(size, int) and size != self.vocab_size:
            raise ValueError(f"tokenizer: vocabulary of {size} ids, but the evaluator's token embedding "
                             f"has {self.vocab_size} rows (CLIP's is 49408)")
        self.tokenizer = tokenizer

    def save_safetensors(self, path: str | Path) -> None:
        """Write the weights as safetensors (no pickle), loadable with `from_checkpoint`."""
        from safetensors.torch import save_file
        save_file({k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}, str(path))

    # --- encoders ------------------------------------------------------------------------------
    def encode_motion(self, features_pair, lengths=None, batch_size: int = 64) -> torch.Tensor:
        """Embed two-person motions.

        Args:
            features_pair: `[B, T, 2, 262]` or `[B, T, 524]` (person 1's features then person 2's),
                InterHuman features as SPEC section 2 / InterGen, not normalised. Frames at or past a
                motion's length are ignored (padding).
            lengths: `[B]` valid frame counts in 1..T (default: all T).
            batch_size: motions per forward pass.
        Returns:
            float32 `[B, 512]` on the evaluator's device, each row of norm `latent_scale`.
        """
        x = torch.as_tensor(np.asarray(features_pair) if not isinstance(features_pair, torch.Tensor)
                            else features_pair, dtype=torch.float32)
        per = self.input_dim + CONTACT_FEATURES
        if x.ndim == 4 and x.shape[2:] == (2, per):
            x = x.reshape(x.shape[0], x.shape[1], 2 * per)
        if x.ndim != 3 or x.shape[2] != 2 * per:
            raise ValueError(f"features_pair: expected [B, T, 2, {per}] or [B, T, {2 * per}], got "
                             f"{tuple(x.shape)}")
        n, t = x.shape[:2]
        if n == 0 or t == 0:
            raise ValueError(f"features_pair: empty batch {tuple(x.shape)}")
        if lengths is None:
            lens = torch.full((n,), t, dtype=torch.long)
        else:
            lens = torch.as_tensor(np.asarray(lengths) if not isinstance(lengths, torch.Tensor) else lengths)
            if lens.shape != (n,) or lens.is_floating_point() and not torch.equal(lens, lens.round()):
                raise ValueError(f"lengths: expected [{n}] integer frame counts, got {tuple(lens.shape)}")
            lens = lens.long()
            if int(lens.min()) < 1 or int(lens.max()) > t:
                raise ValueError(f"lengths: frame counts must lie in 1..{t}, got {lens.tolist()}")
        if int(lens.max()) + 1 > self.motion_encoder.sequence_pos_encoder.pe.shape[0]:
            raise ValueError(f"features_pair: {int(lens.max())} frames exceed the evaluator's "
                             f"{self.motion_encoder.sequence_pos_encoder.pe.shape[0] - 1}-frame limit")
        if not torch.isfinite(x).all():
            raise ValueError("features_pair: contains NaN or inf")
        bs = _metrics._pos_int(batch_size, "batch_size")
        outs = []
        dev = self.device
        with torch.no_grad():
            for s in range(0, n, bs):
                lb = lens[s: s + bs]
                tm = int(lb.max())
                xb = x[s: s + bs, :tm].to(dev)
                valid = (torch.arange(tm)[None, :] < lb[:, None]).to(dev)
                emb = self.motion_encoder(xb, valid)
                outs.append(emb / emb.norm(dim=-1, keepdim=True) * self.latent_scale)
        return torch.cat(outs).float()

    def encode_text(self, captions: Sequence[str], batch_size: int = 64) -> torch.Tensor:
        """Embed captions: float32 `[N, 512]` on the evaluator's device, rows of norm `latent_scale`."""
        if isinstance(captions, str) or not isinstance(captions, (list, tuple)) or \
                not all(isinstance(c, str) for c in captions):
            raise ValueError("captions must be a list of str")
        if self.tokenizer is None:
            raise ValueError("encode_text: no CLIP tokenizer. Install the `clip` (openai) or "
                             "`open_clip_torch` package, set INTERCMDM_CLIP_BPE, or pass bpe_path= "
                             f"(CLIP's {CLIP_BPE_NAME}) to InterCLIPEvaluator.from_checkpoint")
        bs = _metrics._pos_int(batch_size, "batch_size")
        outs = []
        dev = self.device
        with torch.no_grad():
            for s in range(0, len(captions), bs):
                ids = torch.as_tensor(self.tokenizer(list(captions[s: s + bs]))).long()
                if ids.ndim != 2 or ids.shape[1] != self.context_length:
                    raise ValueError(f"tokenizer: expected ids [N, {self.context_length}], got {tuple(ids.shape)}")
                if int(ids.max()) >= self.vocab_size or int(ids.min()) < 0:
                    raise ValueError(f"tokenizer: ids outside the evaluator's vocabulary of {self.vocab_size}")
                ids = ids.to(dev)
                x = self.token_embedding(ids) + self.positional_embedding
                h = self.text_ln(self.textTransEncoder(x))
                h = h[torch.arange(ids.shape[0], device=dev), ids.argmax(dim=-1)]
                emb = self.out(h)
                outs.append(emb / emb.norm(dim=-1, keepdim=True) * self.latent_scale)
        if not outs:
            return torch.zeros(0, self.embed_dim, device=dev)
        return torch.cat(outs).float()


# ================================================================================================
# Checkpoint reading and checking
# ================================================================================================
def _read_state_dict(path: Path, allow_pickle: bool) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise FileNotFoundError(f"InterCLIP evaluator checkpoint {str(path)!r} does not exist. "
                                f"{GET_CHECKPOINT_HELP}")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file
        try:
            obj = load_file(str(path))
        except Exception as exc:  # safetensors raises its own error types
            raise ValueError(f"{path}: unreadable safetensors file: {exc}") from exc
    else:
        try:
            obj = torch.load(str(path), map_location="cpu", weights_only=not allow_pickle)
        except Exception as exc:  # corrupt zip / pickle, or objects refused by weights_only
            hint = ("" if allow_pickle else
                    " If this is InterGen's released interclip.ckpt and you trust it, load it with "
                    "allow_pickle=True (it may hold non-tensor objects that weights_only refuses).")
            raise ValueError(f"{path}: cannot read the checkpoint ({type(exc).__name__}: {exc}).{hint}") from exc
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or not obj or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(f"{path}: not an InterCLIP evaluator checkpoint (expected a state dict of tensors, "
                         "or a Lightning checkpoint with one under 'state_dict')")
    state = {}
    for k, v in obj.items():
        key = k[len("model."):] if k.startswith("model.") else k
        state[key] = v
    return state


def _count_layers(state: dict, prefix: str) -> int:
    idx = {int(m.group(1)) for k in state for m in [re.match(re.escape(prefix) + r"(\d+)\.", k)] if m}
    return max(idx) + 1 if idx else 0


def _infer_hparams(state: dict, path: Path) -> dict:
    need = ["motion_encoder.query_token", "motion_encoder.embed_motion.weight",
            "motion_encoder.sequence_pos_encoder.pe", "motion_encoder.transformer.layers.0.linear1.weight",
            "motion_encoder.out.weight", "token_embedding.weight", "positional_embedding",
            "textTransEncoder.layers.0.linear1.weight", "out.weight"]
    missing = [k for k in need if k not in state]
    if missing:
        found = sorted(state)[:8]
        raise ValueError(f"{path}: not an InterCLIP evaluator checkpoint: keys {missing} are missing "
                         f"(found {len(state)} keys, e.g. {found}). {GET_CHECKPOINT_HELP}")
    try:
        return {
            "latent_dim": int(state["motion_encoder.query_token"].shape[1]),
            "input_dim": int(state["motion_encoder.embed_motion.weight"].shape[1]) // 2,
            "pe_len": int(state["motion_encoder.sequence_pos_encoder.pe"].shape[0]),
            "ff_size": int(state["motion_encoder.transformer.layers.0.linear1.weight"].shape[0]),
            "num_layers": _count_layers(state, "motion_encoder.transformer.layers."),
            "embed_dim": int(state["motion_encoder.out.weight"].shape[0]),
            "vocab_size": int(state["token_embedding.weight"].shape[0]),
            "text_width": int(state["token_embedding.weight"].shape[1]),
            "context_length": int(state["positional_embedding"].shape[0]),
            "text_ff_size": int(state["textTransEncoder.layers.0.linear1.weight"].shape[0]),
            "text_layers": _count_layers(state, "textTransEncoder.layers."),
        }
    except (IndexError, AttributeError) as exc:
        raise ValueError(f"{path}: not an InterCLIP evaluator checkpoint: unexpected tensor ranks ({exc})") from exc


def _check_keys(expected: dict, state: dict, path: Path) -> None:
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    shapes = sorted(f"{k}: checkpoint {tuple(state[k].shape)}, expected {tuple(expected[k].shape)}"
                    for k in set(expected) & set(state) if tuple(state[k].shape) != tuple(expected[k].shape))
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys {missing[:6]}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys {unexpected[:6]}")
        if shapes:
            parts.append(f"{len(shapes)} mis-shaped tensors {shapes[:4]}")
        raise ValueError(f"{path}: keys do not match InterGen's InterCLIP evaluator: " + "; ".join(parts))


# ================================================================================================
# Evaluation entry point
# ================================================================================================
def evaluate_t2m(checkpoint: str | Path | InterCLIPEvaluator, *, gen_features, gen_captions: Sequence[str],
                 gt_features, gen_lengths=None, gt_lengths=None, gt_captions: Sequence[str] | None = None,
                 mm_features=None, mm_lengths=None, batch_size: int = 32, diversity_times: int = 300,
                 mm_times: int = 10, seed: int = 0, emb_scale: float = _metrics.INTERHUMAN_EMB_SCALE,
                 divide_by: float = _metrics.INTERHUMAN_DIVIDE_BY, query: str = "text",
                 tokenizer: Callable | None = None, bpe_path: str | Path | None = None,
                 device: str | torch.device = "cpu", allow_pickle: bool = False) -> dict:
    """FID, R-precision top-1/2/3, MM Dist, Diversity and MultiModality with InterGen's evaluator.

    Args:
        checkpoint: path of the released InterCLIP checkpoint (or an evaluator already loaded with
            `from_checkpoint`). Required: a random-weight evaluator gives no result.
        gen_features: `[N, T, 2, 262]` generated motions (InterHuman features, not normalised);
            `gen_captions`: their N captions; `gen_lengths`: optional `[N]` frame counts.
        gt_features, gt_lengths: the ground-truth test motions `[M, T, 2, 262]`, `[M]` (FID reference);
            `gt_captions`: optional, adds ground-truth rows to the result.
        mm_features: optional `[n_texts, n_gen, T, 2, 262]` repeated generations for MultiModality;
            `mm_lengths`: `[n_texts]` or `[n_texts, n_gen]`.
        batch_size, diversity_times, mm_times, seed, emb_scale, divide_by, query: see
            `metrics.t2m_metrics` (InterHuman conventions by default).
    Returns:
        `metrics.t2m_metrics`'s dict plus `"evaluator"` (the checkpoint path).
    """
    if isinstance(checkpoint, InterCLIPEvaluator):
        if checkpoint.checkpoint_path is None:
            raise ValueError("checkpoint: this InterCLIPEvaluator has random weights; evaluate_t2m needs "
                             f"the released evaluator checkpoint. {GET_CHECKPOINT_HELP}")
        ev = checkpoint
    else:
        if checkpoint is None or not str(checkpoint).strip():
            raise ValueError("checkpoint: evaluate_t2m needs the path of InterGen's released InterCLIP "
                             f"evaluator; metrics from random weights are meaningless. {GET_CHECKPOINT_HELP}")
        ev = InterCLIPEvaluator.from_checkpoint(checkpoint, tokenizer=tokenizer, bpe_path=bpe_path,
                                                device=device, allow_pickle=allow_pickle)
    if tokenizer is not None and ev.tokenizer is not tokenizer:
        ev.set_tokenizer(tokenizer)
    gen_captions = list(gen_captions)
    gen_m = ev.encode_motion(gen_features, gen_lengths).cpu().numpy()
    if len(gen_captions) != gen_m.shape[0]:
        raise ValueError(f"gen_captions: {len(gen_captions)} captions for {gen_m.shape[0]} generated motions")
    gen_t = ev.encode_text(gen_captions).cpu().numpy()
    gt_m = ev.encode_motion(gt_features, gt_lengths).cpu().numpy()
    gt_t = None
    if gt_captions is not None:
        gt_captions = list(gt_captions)
        if len(gt_captions) != gt_m.shape[0]:
            raise ValueError(f"gt_captions: {len(gt_captions)} captions for {gt_m.shape[0]} ground-truth motions")
        gt_t = ev.encode_text(gt_captions).cpu().numpy()
    mm = None
    if mm_features is not None:
        x = torch.as_tensor(np.asarray(mm_features) if not isinstance(mm_features, torch.Tensor)
                            else mm_features, dtype=torch.float32)
        if x.ndim != 5:
            raise ValueError(f"mm_features: expected [n_texts, n_gen, T, 2, 262], got {tuple(x.shape)}")
        nt, ng = x.shape[:2]
        lens = None
        if mm_lengths is not None:
            lens = torch.as_tensor(np.asarray(mm_lengths)).long()
            if lens.shape == (nt,):
                lens = lens[:, None].expand(nt, ng)
            if lens.shape != (nt, ng):
                raise ValueError(f"mm_lengths: expected [{nt}] or [{nt}, {ng}], got {tuple(lens.shape)}")
            lens = lens.reshape(-1)
        mm = ev.encode_motion(x.reshape(nt * ng, *x.shape[2:]), lens).cpu().numpy().reshape(nt, ng, -1)
    out = _metrics.t2m_metrics(gen_t, gen_m, gt_m, mm, gt_text_emb=gt_t, batch_size=batch_size,
                               diversity_times=diversity_times, mm_times=mm_times, seed=seed,
                               emb_scale=emb_scale, divide_by=divide_by, query=query)
    out["evaluator"] = str(ev.checkpoint_path)
    return out
