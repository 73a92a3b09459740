"""The frozen word-piece text transformers (BERT and DistilBERT) in plain PyTorch, and their tokenizer.

Why not transformers: the generating process (CLI, worker, bench) only ever runs these two encoders
forward, and importing transformers' model classes costs about 1.5 s and 90-130 MiB of Python modules
(sympy, torch._dynamo, torch.distributed: about 1,200 modules) in every process that generates
(docs/ENGINE.md, "Peak RSS"). This module reads a Hugging Face model folder itself:

- `config.json` (`model_type` "bert" or "distilbert");
- the weights, `model.safetensors` (or `pytorch_model.bin`, read with `weights_only=True`), with or
  without the `bert.` / `distilbert.` prefix of a task model; the pooler and heads are ignored;
- the tokenizer, `tokenizer.json` through the `tokenizers` package (the library transformers' fast
  tokenizers wrap), else `vocab.txt` as a BERT word-piece tokenizer.

Both models are the same post-LayerNorm encoder: embeddings (word + position [+ token type]) and a
LayerNorm, then per layer `h = LN(h + O(attn(Q h, K h, V h)))`, `h = LN(h + W2 gelu(W1 h))`, with the
exact (erf) GELU and padding keys masked out. tests/test_text.py holds it to transformers' own
forward on the real MiniLM weights and on a random DistilBERT (max difference under 1e-4), and the
tokenizer to transformers' AutoTokenizer on the same captions (ids equal).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class WordPieceConfig:
    """What the encoder needs of a Hugging Face `config.json`, in one form for both model types."""
    model_type: str            # "bert" | "distilbert"
    vocab_size: int = 30522
    dim: int = 768
    layers: int = 6
    heads: int = 12
    ffn_dim: int = 3072
    max_positions: int = 512
    type_vocab_size: int = 0   # 0: no token-type embedding (DistilBERT)
    eps: float = 1e-12

    @classmethod
    def from_hf(cls, d: dict) -> "WordPieceConfig":
        kind = d.get("model_type")
        if kind == "bert":
            act, pos = d.get("hidden_act", "gelu"), d.get("position_embedding_type", "absolute")
            if act != "gelu" or pos != "absolute":
                raise ValueError(f"unsupported BERT variant (hidden_act={act!r}, "
                                 f"position_embedding_type={pos!r}); only gelu / absolute is implemented")
            return cls("bert", d["vocab_size"], d["hidden_size"], d["num_hidden_layers"],
                       d["num_attention_heads"], d["intermediate_size"], d.get("max_position_embeddings", 512),
                       d.get("type_vocab_size", 2), float(d.get("layer_norm_eps", 1e-12)))
        if kind == "distilbert":
            act = d.get("activation", "gelu")
            if act != "gelu" or d.get("sinusoidal_pos_embds", False):
                raise ValueError(f"unsupported DistilBERT variant (activation={act!r}, sinusoidal_pos_embds="
                                 f"{d.get('sinusoidal_pos_embds')!r}); only gelu with learned positions")
            return cls("distilbert", d.get("vocab_size", 30522), d.get("dim", 768), d.get("n_layers", 6),
                       d.get("n_heads", 12), d.get("hidden_dim", 3072), d.get("max_position_embeddings", 512), 0,
                       1e-12)
        raise ValueError(f"model_type {kind!r} is not a word-piece encoder this project runs (bert, distilbert)")


def _param(*shape: int) -> nn.Parameter:
    # uninitialised on purpose: `load_encoder` assigns the file's tensors and `init_random` fills them.
    # (nn.Linear's own initialisation, or building on the meta device, imports torch._dynamo: 1.3 s.)
    return nn.Parameter(torch.empty(*shape), requires_grad=False)


class _Linear(nn.Module):
    def __init__(self, din: int, dout: int):
        super().__init__()
        self.weight, self.bias = _param(dout, din), _param(dout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.weight, self.bias)


class _LayerNorm(nn.Module):
    def __init__(self, dim: int, eps: float):
        super().__init__()
        self.weight, self.bias, self.eps = _param(dim), _param(dim), eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.layer_norm(x, self.weight.shape, self.weight, self.bias, self.eps)


class _Layer(nn.Module):
    def __init__(self, c: WordPieceConfig):
        super().__init__()
        self.heads = c.heads
        self.q, self.k, self.v, self.o = (_Linear(c.dim, c.dim) for _ in range(4))
        self.ln1 = _LayerNorm(c.dim, c.eps)
        self.ff1 = _Linear(c.dim, c.ffn_dim)
        self.ff2 = _Linear(c.ffn_dim, c.dim)
        self.ln2 = _LayerNorm(c.dim, c.eps)

    def forward(self, h: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        n, L, d = h.shape

        def split(x):
            return x.view(n, L, self.heads, d // self.heads).transpose(1, 2)

        a = F.scaled_dot_product_attention(split(self.q(h)), split(self.k(h)), split(self.v(h)),
                                           attn_mask=keep[:, None, None, :])
        h = self.ln1(h + self.o(a.transpose(1, 2).reshape(n, L, d)))
        return self.ln2(h + self.ff2(F.gelu(self.ff1(h))))


class WordPieceEncoder(nn.Module):
    """BERT / DistilBERT encoder: `forward(ids [n, L], keep [n, L] bool) -> last hidden states [n, L, dim]`.

    Built with uninitialised weights: load them (`load_encoder`) or draw them (`init_random`)."""

    def __init__(self, c: WordPieceConfig):
        super().__init__()
        if c.dim % c.heads:
            raise ValueError(f"width {c.dim} does not split over {c.heads} attention heads")
        self.config = c
        self.word = _param(c.vocab_size, c.dim)
        self.pos = _param(c.max_positions, c.dim)
        self.tok_type = _param(c.type_vocab_size, c.dim) if c.type_vocab_size else None
        self.ln = _LayerNorm(c.dim, c.eps)
        self.layers = nn.ModuleList(_Layer(c) for _ in range(c.layers))

    def forward(self, ids: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        h = F.embedding(ids, self.word)
        if self.tok_type is not None:       # one sequence per caption: token type 0 everywhere
            h = h + self.tok_type[0]
        h = self.ln(h + self.pos[: ids.shape[1]])
        for layer in self.layers:
            h = layer(h, keep)
        return h

    def init_random(self, seed: int) -> "WordPieceEncoder":
        """Seeded weights in the Hugging Face initialisation (normal(0, 0.02), biases 0, LayerNorm
        1 / 0), for tests and benchmarks that need the architecture, not its meaning."""
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for name, p in self.named_parameters():
                if name.startswith("ln.") or ".ln" in name:
                    p.fill_(1.0 if name.endswith("weight") else 0.0)
                elif name.endswith("bias"):
                    p.zero_()
                else:
                    p.normal_(0.0, 0.02, generator=g)
        return self


def _hf_names(c: WordPieceConfig) -> dict[str, str]:
    """Our parameter name -> the Hugging Face name (without a task model's prefix)."""
    if c.model_type == "bert":
        m = {"word": "embeddings.word_embeddings.weight", "pos": "embeddings.position_embeddings.weight",
             "tok_type": "embeddings.token_type_embeddings.weight"}
        emb_ln, layer = "embeddings.LayerNorm", "encoder.layer.{i}."
        parts = {"q": "attention.self.query", "k": "attention.self.key", "v": "attention.self.value",
                 "o": "attention.output.dense", "ln1": "attention.output.LayerNorm", "ff1": "intermediate.dense",
                 "ff2": "output.dense", "ln2": "output.LayerNorm"}
    else:
        m = {"word": "embeddings.word_embeddings.weight", "pos": "embeddings.position_embeddings.weight"}
        emb_ln, layer = "embeddings.LayerNorm", "transformer.layer.{i}."
        parts = {"q": "attention.q_lin", "k": "attention.k_lin", "v": "attention.v_lin", "o": "attention.out_lin",
                 "ln1": "sa_layer_norm", "ff1": "ffn.lin1", "ff2": "ffn.lin2", "ln2": "output_layer_norm"}
    for s in ("weight", "bias"):
        m[f"ln.{s}"] = f"{emb_ln}.{s}"
        for i in range(c.layers):
            for ours, theirs in parts.items():
                m[f"layers.{i}.{ours}.{s}"] = layer.format(i=i) + f"{theirs}.{s}"
    return m


def _read_weights(folder: Path) -> dict[str, torch.Tensor]:
    st, pt = folder / "model.safetensors", folder / "pytorch_model.bin"
    if st.is_file():
        from safetensors.torch import load_file
        return load_file(str(st))
    if pt.is_file():
        return torch.load(str(pt), map_location="cpu", weights_only=True)
    raise FileNotFoundError(f"{folder} holds neither model.safetensors nor pytorch_model.bin")


def load_encoder(folder: str | Path) -> WordPieceEncoder:
    """The encoder of a Hugging Face model folder, in fp32 on the CPU, frozen in eval mode.

    Raises:
        FileNotFoundError: no config.json or weights in `folder`.
        ValueError: a model type or variant this module does not implement, or a weight missing or of
            the wrong shape (the message names it).
    """
    folder = Path(folder)
    cfg_file = folder / "config.json"
    if not cfg_file.is_file():
        raise FileNotFoundError(f"{folder} holds no config.json")
    c = WordPieceConfig.from_hf(json.loads(cfg_file.read_text(encoding="utf-8")))
    sd = _read_weights(folder)
    prefix = next((p for p in ("", "bert.", "distilbert.") if p + "embeddings.word_embeddings.weight" in sd), None)
    if prefix is None:
        raise ValueError(f"{folder}: the weights hold no embeddings.word_embeddings.weight")
    enc = WordPieceEncoder(c)
    ours = {}
    for name, p in enc.named_parameters():
        key = prefix + _hf_names(c)[name]
        t = sd.get(key)
        if t is None or tuple(t.shape) != tuple(p.shape):
            raise ValueError(f"{folder}: weight {key} is " + ("missing" if t is None else
                             f"{tuple(t.shape)}, expected {tuple(p.shape)}"))
        ours[name] = t.float()
    enc.load_state_dict(ours, assign=True)
    return enc.eval().requires_grad_(False)


class WordPieceTokenizer:
    """`tokenizers`' BERT word-piece tokenizer: `[CLS] pieces [SEP]`, cut to `max_tokens`, padded to the
    longest caption of a call. `__call__(captions) -> (ids [n, L] long, keep [n, L] bool)`."""

    def __init__(self, folder: str | Path, max_tokens: int):
        try:
            from tokenizers import Tokenizer
        except ImportError as exc:
            raise ImportError("the DistilBERT and MiniLM text encoders need the tokenizers package: "
                              "pip install tokenizers", name="tokenizers") from exc
        folder = Path(folder)
        if (folder / "tokenizer.json").is_file():
            tok = Tokenizer.from_file(str(folder / "tokenizer.json"))
        elif (folder / "vocab.txt").is_file():
            from tokenizers.implementations import BertWordPieceTokenizer
            lower = True
            if (folder / "tokenizer_config.json").is_file():
                lower = bool(json.loads((folder / "tokenizer_config.json").read_text(encoding="utf-8"))
                             .get("do_lower_case", True))
            tok = BertWordPieceTokenizer(str(folder / "vocab.txt"), lowercase=lower)._tokenizer
        else:
            raise FileNotFoundError(f"{folder} holds neither tokenizer.json nor vocab.txt")
        pad = tok.token_to_id("[PAD]")
        tok.enable_truncation(max_length=max_tokens)
        tok.enable_padding(pad_id=0 if pad is None else pad, pad_token="[PAD]")
        self._tok = tok

    def __call__(self, captions: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        enc = self._tok.encode_batch(captions)
        ids = torch.tensor([e.ids for e in enc], dtype=torch.long)
        keep = torch.tensor([e.attention_mask for e in enc], dtype=torch.bool)
        return ids, keep

