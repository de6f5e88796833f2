"""A BERT sentence encoder in numpy: the forward pass of a sentence-transformers model folder
(all-MiniLM-L6-v2: 6 layers, 12 heads, 384-d, mean pooling, unit length), read straight from
its `model.safetensors`, `config.json` and `tokenizer.json`.

Why not sentence-transformers: importing it (with transformers, torch and scikit-learn) takes
6-8 s in every process that refines, for a few hundred short labels whose forward pass takes
milliseconds. This encoder needs numpy, scipy (erf) and the `tokenizers` package (the same
WordPiece tokenizer file sentence-transformers reads).

No padding and float64 throughout: a text attends to its own tokens only, so the other texts of
its batch change its vector by float64 rounding at most (below the float32 the embedder
returns), and the BLAS thread count not at all (tested). It agrees with sentence-transformers'
float32 output to about 2e-7 per component (`tests/test_embedder.py`)."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from ..errors import ConfigError

_DTYPES = {"F64": np.float64, "F32": np.float32, "F16": np.float16, "I64": np.int64, "I32": np.int32}


def read_safetensors(path: Path) -> dict[str, np.ndarray]:
    """Every tensor of a .safetensors file (an 8-byte header length, a JSON header, raw
    little-endian data), as numpy arrays; ConfigError naming the file when it is not one."""
    path = Path(path)
    try:
        raw = path.read_bytes()
        (n,) = struct.unpack("<Q", raw[:8])
        header = json.loads(raw[8:8 + n])
    except (OSError, struct.error, ValueError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not a readable .safetensors file ({exc})") from exc
    out, base = {}, 8 + n
    for name, spec in header.items():
        if name == "__metadata__":
            continue
        dtype = _DTYPES.get(spec.get("dtype"))
        if dtype is None:
            raise ConfigError(f"{path}: tensor {name} has dtype {spec.get('dtype')}, which this reader does not know")
        begin, end = spec["data_offsets"]
        arr = np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder("<"), count=(end - begin) // np.dtype(dtype).itemsize,
                            offset=base + begin)
        out[name] = arr.reshape(spec["shape"])
    return out


def _layer_norm(x: np.ndarray, w: np.ndarray, b: np.ndarray, eps: float) -> np.ndarray:
    mu = x.mean(axis=-1, keepdims=True)
    var = ((x - mu) ** 2).mean(axis=-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * w + b


def _gelu(x: np.ndarray) -> np.ndarray:
    from scipy.special import erf

    return 0.5 * x * (1.0 + erf(x / np.sqrt(2.0)))


class BertEncoder:
    """`encode(texts)`: (len(texts), hidden) float64 unit rows, the mean of the last layer's
    token states (every token, [CLS] and [SEP] included, as sentence-transformers' mean pooling)."""

    def __init__(self, folder: str | Path):
        folder = Path(folder)
        config = self._json(folder / "config.json")
        if config.get("model_type") != "bert" or config.get("hidden_act") != "gelu" \
                or config.get("position_embedding_type", "absolute") != "absolute":
            raise ConfigError(f"{folder / 'config.json'}: this encoder runs BERT models with gelu and absolute "
                              f"positions; got model_type={config.get('model_type')!r}, "
                              f"hidden_act={config.get('hidden_act')!r}")
        pooling = folder / "1_Pooling" / "config.json"
        if pooling.exists():
            modes = {k: v for k, v in self._json(pooling).items() if k.startswith("pooling_mode") and v}
            if set(modes) != {"pooling_mode_mean_tokens"}:
                raise ConfigError(f"{pooling}: only mean pooling is supported, got {sorted(modes)}")
        st_config = folder / "sentence_bert_config.json"
        max_tokens = int(self._json(st_config).get("max_seq_length", 512)) if st_config.exists() else 512
        self.heads = int(config["num_attention_heads"])
        self.layers = int(config["num_hidden_layers"])
        self.eps = float(config.get("layer_norm_eps", 1e-12))
        self.dim = int(config["hidden_size"])
        weights = read_safetensors(folder / "model.safetensors")
        prefix = "bert." if "bert.embeddings.word_embeddings.weight" in weights else ""

        def w(name: str, f64: bool = True) -> np.ndarray:
            key = prefix + name
            if key not in weights:
                raise ConfigError(f"{folder / 'model.safetensors'}: tensor {key} is missing")
            return weights[key].astype(np.float64) if f64 else weights[key]

        self.word = w("embeddings.word_embeddings.weight", f64=False)     # gathered row by row
        self.position = w("embeddings.position_embeddings.weight")
        self.token_type = w("embeddings.token_type_embeddings.weight")
        self.emb_norm = (w("embeddings.LayerNorm.weight"), w("embeddings.LayerNorm.bias"))
        self.blocks = []
        for i in range(self.layers):
            p = f"encoder.layer.{i}."
            qkv_w = np.concatenate([w(p + f"attention.self.{n}.weight") for n in ("query", "key", "value")]).T
            qkv_b = np.concatenate([w(p + f"attention.self.{n}.bias") for n in ("query", "key", "value")])
            self.blocks.append({
                "qkv": (np.ascontiguousarray(qkv_w), qkv_b),
                "out": (np.ascontiguousarray(w(p + "attention.output.dense.weight").T), w(p + "attention.output.dense.bias")),
                "norm1": (w(p + "attention.output.LayerNorm.weight"), w(p + "attention.output.LayerNorm.bias")),
                "up": (np.ascontiguousarray(w(p + "intermediate.dense.weight").T), w(p + "intermediate.dense.bias")),
                "down": (np.ascontiguousarray(w(p + "output.dense.weight").T), w(p + "output.dense.bias")),
                "norm2": (w(p + "output.LayerNorm.weight"), w(p + "output.LayerNorm.bias")),
            })
        self.max_tokens = min(max_tokens, len(self.position))
        self._tokenizer = self._load_tokenizer(folder / "tokenizer.json")

    @staticmethod
    def _json(path: Path) -> dict:
        try:
            return json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{path}: not a readable JSON file ({exc})") from exc

    def _load_tokenizer(self, path: Path):
        try:
            from tokenizers import Tokenizer
        except ImportError as exc:
            raise ConfigError("the text embedder needs the 'tokenizers' package: "
                              "pip install 'conceptgraphs_refobj[text]'") from exc
        try:
            tok = Tokenizer.from_file(str(path))
        except Exception as exc:  # the Rust side raises its own exception type
            raise ConfigError(f"{path}: not a readable tokenizer file ({exc})") from exc
        tok.no_padding()
        tok.enable_truncation(max_length=self.max_tokens)
        return tok

    def token_ids(self, text: str) -> list[int]:
        return list(self._tokenizer.encode(text).ids)

    def encode(self, texts: list[str]) -> np.ndarray:
        """(len(texts), dim) unit rows. The tokens of all texts run through the dense layers as
        one matrix (no padding: a row's product does not involve the others' values); each text
        attends to its own tokens only (texts of one token count together)."""
        if not texts:
            return np.zeros((0, self.dim))
        ids = [self.token_ids(t) for t in texts]
        lengths = np.array([len(t) for t in ids])
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        groups = []                                   # (text rows, (b, n) token rows) per token count
        for n in np.unique(lengths):
            rows = np.flatnonzero(lengths == n)
            groups.append((rows, starts[rows][:, None] + np.arange(n)))
        h, dim = self.heads, self.dim
        d = dim // h
        positions = np.concatenate([np.arange(n) for n in lengths])
        x = self.word[np.concatenate(ids)].astype(np.float64) + self.position[positions] + self.token_type[0]
        x = _layer_norm(x, *self.emb_norm, self.eps)                           # (tokens, dim)
        for blk in self.blocks:
            qkv = x @ blk["qkv"][0] + blk["qkv"][1]                            # (tokens, 3 dim)
            ctx = np.empty_like(x)
            for _, tok in groups:
                b, n = tok.shape
                q, k, v = (qkv[tok][:, :, j * dim:(j + 1) * dim].reshape(b, n, h, d).transpose(0, 2, 1, 3)
                           for j in range(3))                                  # (b, h, n, d)
                scores = q @ k.transpose(0, 1, 3, 2) / np.sqrt(d)             # (b, h, n, n)
                scores -= scores.max(axis=-1, keepdims=True)
                att = np.exp(scores)
                att /= att.sum(axis=-1, keepdims=True)
                ctx[tok] = (att @ v).transpose(0, 2, 1, 3).reshape(b, n, dim)
            x = _layer_norm(ctx @ blk["out"][0] + blk["out"][1] + x, *blk["norm1"], self.eps)
            ff = _gelu(x @ blk["up"][0] + blk["up"][1]) @ blk["down"][0] + blk["down"][1]
            x = _layer_norm(ff + x, *blk["norm2"], self.eps)
        out = np.empty((len(texts), dim))
        for rows, tok in groups:
            out[rows] = x[tok].mean(axis=1)
        return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
