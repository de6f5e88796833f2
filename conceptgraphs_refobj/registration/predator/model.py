"""PREDATOR in plain PyTorch: KPConv encoder-decoder with an overlap-attention bottleneck.

Layout (Huang et al. 2021, Fig. 2):

* encoder: a simple KPConv block then ResNet bottleneck blocks, strided ones
  moving to the next (2x coarser) level; both clouds run stacked together;
* overlap-attention module at the coarsest level: a bottleneck 1x1 conv, then
  self (DGCNN edge conv on a k-NN graph) / cross (multi-head attention between
  the clouds) / self layers, a projection and a coarse overlap score;
* the cross-overlap score (soft matching of normalised coarse features with a
  learned temperature), the coarse score and the conditioned features enter
  the decoder (nearest upsampling + skip concatenation + unary layers);
* outputs: L2-normalised point features, overlap and matchability scores in [0, 1].

Normalisation is the official "batch norm": a parameter-free instance norm over
all points of both clouds together.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

ARCHITECTURES = {
    # the official 3DMatch / KITTI layout
    "indoor": ["simple", "resnetb", "resnetb_strided", "resnetb", "resnetb", "resnetb_strided",
               "resnetb", "resnetb", "resnetb_strided", "resnetb", "resnetb",
               "nearest_upsample", "unary", "nearest_upsample", "unary", "nearest_upsample", "last_unary"],
    # the official ModelNet layout
    "modelnet": ["simple", "resnetb", "resnetb", "resnetb_strided", "resnetb", "resnetb",
                 "resnetb_strided", "resnetb", "resnetb", "nearest_upsample", "unary", "unary",
                 "nearest_upsample", "unary", "last_unary"],
    # the indoor layout cut to three levels
    "small": ["simple", "resnetb", "resnetb_strided", "resnetb", "resnetb", "resnetb_strided",
              "resnetb", "resnetb", "nearest_upsample", "unary", "nearest_upsample", "last_unary"],
}


@dataclass(frozen=True)
class PredatorConfig:
    architecture: tuple = tuple(ARCHITECTURES["indoor"])
    num_layers: int = 4
    first_subsampling_dl: float = 0.025
    first_feats_dim: int = 128
    final_feats_dim: int = 32
    in_feats_dim: int = 1
    conv_radius: float = 2.5
    num_kernel_points: int = 15
    KP_extent: float = 2.0
    gnn_feats_dim: int = 256
    dgcnn_k: int = 10
    num_head: int = 4
    nets: tuple = ("self", "cross", "self")
    neighbor_limits: tuple = (40, 40, 40, 40)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["architecture"], d["nets"], d["neighbor_limits"] = (list(d["architecture"]), list(d["nets"]),
                                                             list(d["neighbor_limits"]))
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "PredatorConfig":
        d = dict(d)
        for key in ("architecture", "nets", "neighbor_limits"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)


PRESETS = {
    # configs/train/indoor.yaml of the official code
    "indoor": PredatorConfig(),
    # configs/train/modelnet.yaml
    "modelnet": PredatorConfig(architecture=tuple(ARCHITECTURES["modelnet"]), num_layers=3,
                               first_subsampling_dl=0.06, first_feats_dim=512, final_feats_dim=96,
                               conv_radius=2.75, neighbor_limits=(40, 40, 40)),
    # ours: CPU-sized, for ~1 m furniture seen at 2.5 cm
    "small": PredatorConfig(architecture=tuple(ARCHITECTURES["small"]), num_layers=3, first_feats_dim=64,
                            final_feats_dim=32, gnn_feats_dim=128, neighbor_limits=(40, 40, 40)),
}


def preset(name: str, **overrides) -> PredatorConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown PREDATOR preset '{name}' ({', '.join(PRESETS)})")
    return replace(PRESETS[name], **overrides)


# ----------------------------------------------------------------------------- kernel points
def kernel_dispositions(num_points: int, seed: int = 0, iterations: int = 300) -> np.ndarray:
    """`num_points` kernel points in the unit ball: one at the centre, the rest spread on a
    shell by repulsion (deterministic for a seed). Official checkpoints carry their own."""
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(num_points - 1, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    for _ in range(iterations):
        d = p[:, None, :] - p[None, :, :]
        r2 = (d ** 2).sum(-1) + np.eye(len(p))
        force = (d / r2[..., None] ** 1.5).sum(1)
        p = p + 0.05 * force
        p /= np.linalg.norm(p, axis=1, keepdims=True)
    return np.concatenate([np.zeros((1, 3)), 0.66 * p], axis=0).astype(np.float32)


# ----------------------------------------------------------------------------- blocks
def instance_norm(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """(N, C): each channel normalised over all N points (no affine parameters)."""
    mean = x.mean(dim=0, keepdim=True)
    var = x.var(dim=0, unbiased=False, keepdim=True)
    return (x - mean) / torch.sqrt(var + eps)


def gather_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x[idx] with a zero row appended for the shadow index len(x)."""
    return torch.cat([x, torch.zeros_like(x[:1])], dim=0)[idx]


class KPConv(nn.Module):
    """Rigid kernel point convolution, linear influence, sum aggregation."""

    def __init__(self, num_kernel_points: int, in_dim: int, out_dim: int, extent: float, radius: float):
        super().__init__()
        self.extent = float(extent)
        self.radius = float(radius)
        self.weights = nn.Parameter(torch.empty(num_kernel_points, in_dim, out_dim))
        nn.init.kaiming_uniform_(self.weights, a=math.sqrt(5))
        self.register_buffer("kernel_points", torch.from_numpy(kernel_dispositions(num_kernel_points)) * radius)

    def forward(self, q_pts, s_pts, neighb_inds, x):
        s_pts = torch.cat([s_pts, torch.full_like(s_pts[:1], 1e6)], dim=0)
        rel = s_pts[neighb_inds] - q_pts.unsqueeze(1)                       # (N, H, 3)
        sq = ((rel.unsqueeze(2) - self.kernel_points) ** 2).sum(-1)         # (N, H, K)
        w = torch.clamp(1.0 - torch.sqrt(sq) / self.extent, min=0.0).transpose(1, 2)  # (N, K, H)
        nx = gather_rows(x, neighb_inds)                                    # (N, H, C)
        out = torch.matmul(w, nx).permute(1, 0, 2)                          # (K, N, C)
        out = torch.matmul(out, self.weights).sum(0)                        # (N, O)
        # normalise by the number of neighbours carrying a non-zero feature (official rule)
        count = (nx.sum(-1) > 0).sum(-1).clamp(min=1)
        return out / count.unsqueeze(1)


class Unary(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, norm: bool = True, relu: bool = True):
        super().__init__()
        self.linear = nn.Linear(in_dim, out_dim, bias=False)
        self.norm, self.relu = norm, relu

    def forward(self, x, batch=None):
        x = self.linear(x)
        if self.norm:
            x = instance_norm(x)
        return F.leaky_relu(x, 0.1) if self.relu else x


class SimpleBlock(nn.Module):
    def __init__(self, cfg: PredatorConfig, in_dim: int, out_dim: int, radius: float, layer: int, strided: bool):
        super().__init__()
        self.layer, self.strided = layer, strided
        extent = radius * cfg.KP_extent / cfg.conv_radius
        self.conv = KPConv(cfg.num_kernel_points, in_dim, out_dim // 2, extent, radius)

    def forward(self, x, batch):
        q, s, idx = _conv_inputs(batch, self.layer, self.strided)
        return F.leaky_relu(instance_norm(self.conv(q, s, idx, x)), 0.1)


class ResnetBottleneckBlock(nn.Module):
    def __init__(self, cfg: PredatorConfig, in_dim: int, out_dim: int, radius: float, layer: int, strided: bool):
        super().__init__()
        self.layer, self.strided = layer, strided
        mid = out_dim // 4
        extent = radius * cfg.KP_extent / cfg.conv_radius
        self.unary1 = Unary(in_dim, mid) if in_dim != mid else nn.Identity()
        self.conv = KPConv(cfg.num_kernel_points, mid, mid, extent, radius)
        self.unary2 = Unary(mid, out_dim, relu=False)
        self.shortcut = Unary(in_dim, out_dim, relu=False) if in_dim != out_dim else nn.Identity()

    def forward(self, features, batch):
        q, s, idx = _conv_inputs(batch, self.layer, self.strided)
        x = self.unary1(features)
        x = F.leaky_relu(instance_norm(self.conv(q, s, idx, x)), 0.1)
        x = self.unary2(x)
        if self.strided:  # max pool over the same neighbourhood
            shortcut = gather_rows(features, idx).max(dim=1)[0]
        else:
            shortcut = features
        return F.leaky_relu(x + self.shortcut(shortcut), 0.1)


class NearestUpsample(nn.Module):
    def __init__(self, layer: int):
        super().__init__()
        self.layer = layer

    def forward(self, x, batch):
        return gather_rows(x, batch["upsamples"][self.layer - 1][:, 0])


def _conv_inputs(batch, layer: int, strided: bool):
    if strided:
        return batch["points"][layer + 1], batch["points"][layer], batch["pools"][layer]
    return batch["points"][layer], batch["points"][layer], batch["neighbors"][layer]


# ----------------------------------------------------------------------------- overlap attention
def knn_indices(coords: torch.Tensor, k: int) -> torch.Tensor:
    """(N, k) nearest other points of each point (self excluded)."""
    d = torch.cdist(coords, coords)
    k = min(k, coords.shape[0] - 1)
    return d.topk(k + 1, dim=-1, largest=False, sorted=True)[1][:, 1:]


def edge_features(feats: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """DGCNN edge features by index gather: feats (C, N), idx (N, k) -> (1, 2C, N, k)."""
    neigh = feats[:, idx]                                   # (C, N, k)
    centre = feats.unsqueeze(-1).expand_as(neigh)
    return torch.cat([centre, neigh - centre], dim=0).unsqueeze(0)


def instance_norm2d(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    return F.instance_norm(x, eps=eps)


class SelfAttention(nn.Module):
    """Two stacked edge convolutions on the k-NN graph of the coarse points, then a fusing 1x1 conv."""

    def __init__(self, dim: int, k: int):
        super().__init__()
        self.k = k
        self.conv1 = nn.Conv2d(2 * dim, dim, kernel_size=1, bias=False)
        self.conv2 = nn.Conv2d(2 * dim, 2 * dim, kernel_size=1, bias=False)
        self.conv3 = nn.Conv2d(4 * dim, dim, kernel_size=1, bias=False)

    def forward(self, coords, feats):
        """coords (N, 3), feats (1, C, N) -> (1, C, N)."""
        if coords.shape[0] < 2:
            raise ValueError("self-attention needs at least 2 coarse points per cloud")
        idx = knn_indices(coords, self.k)
        x0 = feats[0]
        x1 = F.leaky_relu(instance_norm2d(self.conv1(edge_features(x0, idx))), 0.2).max(dim=-1)[0][0]
        x2 = F.leaky_relu(instance_norm2d(self.conv2(edge_features(x1, idx))), 0.2).max(dim=-1)[0][0]
        x3 = torch.cat([x0, x1, x2], dim=0)[None, :, :, None]
        return F.leaky_relu(instance_norm2d(self.conv3(x3)), 0.2)[..., 0]


class MultiHeadedAttention(nn.Module):
    def __init__(self, num_heads: int, dim: int):
        super().__init__()
        assert dim % num_heads == 0
        self.head_dim, self.num_heads = dim // num_heads, num_heads
        self.merge = nn.Conv1d(dim, dim, kernel_size=1)
        self.proj = nn.ModuleList([nn.Conv1d(dim, dim, kernel_size=1) for _ in range(3)])

    def forward(self, query, key, value):
        b = query.shape[0]
        # channel c belongs to head c % num_heads (the official split, kept for checkpoint compatibility)
        q, k, v = [p(x).view(b, self.head_dim, self.num_heads, -1) for p, x in zip(self.proj, (query, key, value))]
        scores = torch.einsum("bdhn,bdhm->bhnm", q, k) / self.head_dim ** 0.5
        out = torch.einsum("bhnm,bdhm->bdhn", scores.softmax(dim=-1), v)
        return self.merge(out.contiguous().view(b, self.head_dim * self.num_heads, -1))


class CrossAttention(nn.Module):
    """Attentional propagation: message from the other cloud, MLP on [x, message]."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.attn = MultiHeadedAttention(num_heads, dim)
        # indices 0 and 3 hold the convs (1: instance norm, 2: ReLU), as in the official MLP
        self.mlp = nn.Sequential(nn.Conv1d(2 * dim, 2 * dim, 1), nn.InstanceNorm1d(2 * dim), nn.ReLU(),
                                 nn.Conv1d(2 * dim, dim, 1))
        nn.init.constant_(self.mlp[-1].bias, 0.0)

    def forward(self, x, source):
        return self.mlp(torch.cat([x, self.attn(x, source, source)], dim=1))


class OverlapAttention(nn.Module):
    def __init__(self, dim: int, k: int, num_heads: int, nets):
        super().__init__()
        self.names = tuple(nets)
        self.layers = nn.ModuleList([CrossAttention(dim, num_heads) if n == "cross" else SelfAttention(dim, k)
                                     for n in self.names])
        for n in self.names:
            if n not in ("self", "cross"):
                raise ValueError(f"unknown attention layer '{n}'")

    def forward(self, coords0, coords1, desc0, desc1):
        for layer, name in zip(self.layers, self.names):
            if name == "cross":
                desc0 = desc0 + layer(desc0, desc1)
                desc1 = desc1 + layer(desc1, desc0)
            else:
                desc0, desc1 = layer(coords0, desc0), layer(coords1, desc1)
        return desc0, desc1


# ----------------------------------------------------------------------------- network
class Predator(nn.Module):
    def __init__(self, cfg: PredatorConfig):
        super().__init__()
        self.cfg = cfg
        arch = list(cfg.architecture)
        n_strided = sum("strided" in b for b in arch)
        if n_strided + 1 != cfg.num_layers:
            raise ValueError(f"architecture has {n_strided + 1} levels, num_layers={cfg.num_layers}")
        r = cfg.first_subsampling_dl * cfg.conv_radius
        in_dim, out_dim, layer = cfg.in_feats_dim, cfg.first_feats_dim, 0
        self.encoder = nn.ModuleList()
        self.skip_before: list[int] = []
        skip_dims: list[int] = []
        first_up = next(i for i, b in enumerate(arch) if "upsample" in b)
        for i, name in enumerate(arch[:first_up]):
            strided = "strided" in name
            if strided:
                self.skip_before.append(i)
                skip_dims.append(in_dim)
            if name.startswith("simple"):
                self.encoder.append(SimpleBlock(cfg, in_dim, out_dim, r, layer, strided))
                in_dim = out_dim // 2
            elif name.startswith("resnetb"):
                self.encoder.append(ResnetBottleneckBlock(cfg, in_dim, out_dim, r, layer, strided))
                in_dim = out_dim
            else:
                raise ValueError(f"unsupported encoder block '{name}'")
            if strided:
                layer, r, out_dim = layer + 1, r * 2, out_dim * 2
        skip_dims.append(in_dim)

        g = cfg.gnn_feats_dim
        self.bottleneck = nn.Conv1d(in_dim, g, kernel_size=1, bias=True)
        self.attention = OverlapAttention(g, cfg.dgcnn_k, cfg.num_head, cfg.nets)
        self.attention_proj = nn.Conv1d(g, g, kernel_size=1, bias=True)
        self.coarse_score = nn.Conv1d(g, 1, kernel_size=1, bias=True)
        self.temperature_logit = nn.Parameter(torch.tensor(-5.0))

        self.decoder = nn.ModuleList()
        self.concat_before: list[int] = []
        in_dim, out_dim = g + 2, g + 2
        dec = arch[first_up:]
        for i, name in enumerate(dec):
            if i > 0 and "upsample" in dec[i - 1]:
                in_dim += skip_dims[layer]
                self.concat_before.append(i)
            if name == "nearest_upsample":
                self.decoder.append(NearestUpsample(layer))
            elif name == "unary":
                self.decoder.append(Unary(in_dim, out_dim))
            elif name == "last_unary":
                self.decoder.append(Unary(in_dim, cfg.final_feats_dim + 2, norm=False, relu=False))
            else:
                raise ValueError(f"unsupported decoder block '{name}'")
            in_dim = out_dim
            if "upsample" in name:
                layer, out_dim = layer - 1, out_dim // 2

    def forward(self, batch: dict):
        """batch: `neighbors.to_torch_batch` of a stacked (source, target) pair.

        Returns (features (N, final_feats_dim) unit rows, overlap (N,), matchability (N,)),
        N = both clouds at the finest level, source first."""
        x = batch["features"]
        n_src_c = int(batch["lengths"][-1][0])
        pcd_c = batch["points"][-1]
        skips = []
        for i, block in enumerate(self.encoder):
            if i in self.skip_before:
                skips.append(x)
            x = block(x, batch)

        feats_c = self.bottleneck(x.t().unsqueeze(0))                      # (1, G, Nc)
        src_c, tgt_c = self.attention(pcd_c[:n_src_c], pcd_c[n_src_c:],
                                      feats_c[:, :, :n_src_c], feats_c[:, :, n_src_c:])
        feats_c = self.attention_proj(torch.cat([src_c, tgt_c], dim=-1))
        scores_c = self.coarse_score(feats_c)[0].t()                       # (Nc, 1)
        feats_raw = feats_c[0].t()                                         # (Nc, G)
        feats_norm = F.normalize(feats_raw, p=2, dim=1)

        # cross-overlap: each point's expected coarse score of its soft match in the other cloud
        sim = feats_norm[:n_src_c] @ feats_norm[n_src_c:].t()
        temperature = torch.exp(self.temperature_logit) + 0.03
        s_src = F.softmax(sim / temperature, dim=1) @ scores_c[n_src_c:]
        s_tgt = F.softmax(sim.t() / temperature, dim=1) @ scores_c[:n_src_c]
        x = torch.cat([scores_c, torch.cat([s_src, s_tgt], dim=0), feats_raw], dim=1)

        for i, block in enumerate(self.decoder):
            if i in self.concat_before:
                x = torch.cat([x, skips.pop()], dim=1)
            x = block(x, batch)
        d = self.cfg.final_feats_dim
        feats = F.normalize(x[:, :d], p=2, dim=1)
        overlap = torch.nan_to_num(torch.sigmoid(x[:, d]), nan=0.0, posinf=0.0, neginf=0.0)
        match = torch.nan_to_num(torch.sigmoid(x[:, d + 1]), nan=0.0, posinf=0.0, neginf=0.0)
        return feats, overlap, match


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
