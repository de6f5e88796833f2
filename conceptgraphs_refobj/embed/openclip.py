"""The host's CLIP model (open_clip), loaded from local weights only.

ConceptGraphs computes `clip_ft` with open_clip ViT-H-14 / laion2b_s32b_b79k
(1024-d, L2-normalised image features); embedding reference labels with the same
model puts them in the same space, so they can be compared with `clip_ft`.
Weights are never downloaded: `checkpoint` must point at a local file, or the
file must already sit in the Hugging Face cache that open_clip uses.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError
from .base import Embedder

_HF_CACHE_NAMES = {
    ("ViT-H-14", "laion2b_s32b_b79k"): "models--laion--CLIP-ViT-H-14-laion2B-s32B-b79K",
}


class OpenClipEmbedder(Embedder):
    multimodal = True

    def __init__(self, model_name: str = "ViT-H-14", pretrained: str = "laion2b_s32b_b79k",
                 checkpoint: str | None = None, prompt: str = "an image of {}", device: str = "cpu",
                 model=None, tokenizer=None):
        super().__init__()
        self.model_name = model_name
        self.pretrained = pretrained
        self.space = f"open_clip:{model_name}:{pretrained}"
        self.dim = 1024 if model_name == "ViT-H-14" else 0
        self.prompt = prompt
        self.device = device
        self._checkpoint = checkpoint
        self._model = model          # the host may hand over its already-loaded model
        self._tokenizer = tokenizer

    def find_checkpoint(self) -> Path:
        if self._checkpoint:
            path = Path(self._checkpoint).expanduser()
            if not path.is_file():
                raise ConfigError(f"{path}: open_clip checkpoint file does not exist")
            return path
        cache_name = _HF_CACHE_NAMES.get((self.model_name, self.pretrained))
        roots = [Path.home() / ".cache" / "huggingface" / "hub"]
        if cache_name:
            for root in roots:
                hits = sorted((root / cache_name).glob("snapshots/*/open_clip_*.bin")) + \
                    sorted((root / cache_name).glob("snapshots/*/open_clip_*.safetensors"))
                if hits:
                    return hits[0]
        raise ConfigError(
            f"no local weights for open_clip {self.model_name}/{self.pretrained}: set "
            "embedder.checkpoint=/path/to/open_clip_pytorch_model.bin (downloads are disabled), "
            "or use embedder=sentence for the offline text embedder")

    def _load(self):
        if self._model is None:
            try:
                import open_clip
            except ImportError as exc:
                raise ConfigError("open_clip is missing: pip install 'conceptgraphs_refobj[clip]'") from exc
            ckpt = self.find_checkpoint()
            model, _, _ = open_clip.create_model_and_transforms(self.model_name, pretrained=str(ckpt),
                                                                device=self.device)
            model.eval()
            self._model = model
            self._tokenizer = open_clip.get_tokenizer(self.model_name)
        return self._model

    def _encode(self, texts):
        import torch

        model = self._load()
        with torch.no_grad():
            tokens = self._tokenizer(texts).to(self.device)
            feats = model.encode_text(tokens).float()
            feats = feats / feats.norm(dim=-1, keepdim=True)
        self.dim = int(feats.shape[1])
        return feats.cpu().numpy()
