"""The embedder interface.

An embedder maps texts to L2-normalised vectors in a named *space*
(e.g. ``open_clip:ViT-H-14:laion2b_s32b_b79k`` or ``sentence:all-MiniLM-L6-v2``).
Vectors from two spaces are never compared (the matcher refuses such a pair: `EmbeddingSpaceError`).
"""

from __future__ import annotations

import numpy as np


class Embedder:
    space: str = ""
    dim: int = 0
    #: True when the space also holds *image* features (CLIP), i.e. a map's clip_ft
    #: can be compared with this embedder's text vectors.
    multimodal: bool = False
    prompt: str = "{}"

    def __init__(self):
        self._memo: dict[str, np.ndarray] = {}

    def _encode(self, texts: list[str]) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def embed_texts(self, texts: list[str]) -> np.ndarray:
        """(len(texts), dim) float32, unit rows. Results are memoised per text."""
        todo = [t for t in dict.fromkeys(texts) if t not in self._memo]
        if todo:
            vecs = np.asarray(self._encode(todo), dtype=np.float32)
            vecs /= np.linalg.norm(vecs, axis=1, keepdims=True).clip(min=1e-12)
            self._memo.update(zip(todo, vecs))
        if not texts:
            return np.zeros((0, self.dim), np.float32)
        return np.stack([self._memo[t] for t in texts])

    def embed_labels(self, labels: list[str]) -> np.ndarray:
        """Labels wrapped in the embedder's prompt ("an image of {}" for CLIP)."""
        return self.embed_texts([self.prompt.format(label) for label in labels])

