"""The simulated detector: a Replica-layout scene's semantic mesh rendered at each frame's pose
and degraded like a real segmenter (masks eroded or bleeding, small ones dropped, some missed,
some split in two or fused with a neighbour). The mapper (`mapping/mapper.py`) takes it like any
other segmenter; its wrong-class errors are the mapper's `wrong_class_rate`, applied because
`mislabels` is true.

It reads its error rates from the mapper's config (`MapperConfig`: `min_mask_pixels`,
`erode_pixels`, `bleed_probability`, `miss_probability`, `split_probability`,
`merge_probability`) and draws from the generator the mapper hands it, so a map is one seeded
random stream.
"""

from __future__ import annotations

import numpy as np

from ..io.gt import read_ply_with_face_ids, semantic_names
from .render import Renderer


class SimulatedDetector:
    """`detector(depth, color, pose, rng) -> [(class_name, mask), ...]` for a Replica-layout
    sequence that has its semantic mesh (`habitat/mesh_semantic.ply`, `info_semantic.json`)."""

    mislabels = True
    description = "oracle (semantic mesh render, degraded)"

    def __init__(self, seq, cfg):
        if not seq.semantic_mesh.exists():
            raise FileNotFoundError(f"{seq.semantic_mesh}: the simulated detector needs the semantic mesh")
        self.camera, self.cfg = seq.camera, cfg
        verts, faces, ids = read_ply_with_face_ids(seq.semantic_mesh)
        tri = np.array([f[:3] for f in faces]) if all(len(f) == 3 for f in faces) else \
            np.array([[f[0], f[k], f[k + 1]] for f in faces for k in range(1, len(f) - 1)])
        tri_ids = ids if len(tri) == len(ids) else np.repeat(ids, [len(f) - 2 for f in faces])
        self.renderer = Renderer(verts, tri, tri_ids)
        self.names = {oid: name or "object"
                      for oid, name in semantic_names(seq.root / "habitat" / "info_semantic.json").items()}

    @property
    def vocabulary(self) -> list[str]:
        return sorted(set(self.names.values()))

    def __call__(self, depth, color, pose, rng) -> list[tuple[str, np.ndarray]]:
        _, inst, _ = self.renderer.render(self.camera, pose)
        return [(self.names.get(int(oid), "object"), m) for oid, m in self.masks(inst, rng)]

    def masks(self, inst: np.ndarray, rng) -> list[tuple[int, np.ndarray]]:
        """(object id, mask) pairs of an instance image, with the configured errors."""
        import cv2

        cfg = self.cfg
        scale = (inst.shape[0] * inst.shape[1]) / (1200 * 680)
        min_px = max(int(cfg.min_mask_pixels * scale), 10)
        k = 2 * cfg.erode_pixels + 1
        kernel = np.ones((k, k), np.uint8) if cfg.erode_pixels else None
        ids = [int(o) for o in np.unique(inst) if o >= 0]
        raw = {o: (inst == o).astype(np.uint8) for o in ids}
        out: list[tuple[int, np.ndarray]] = []
        used: set[int] = set()
        for oid in ids:
            if oid in used:
                continue
            mask = raw[oid]
            if rng.uniform() < cfg.merge_probability:  # under-segmentation with a touching object
                grown = cv2.dilate(mask, np.ones((5, 5), np.uint8))
                touching = [o for o in ids if o != oid and o not in used and (raw[o] & grown).any()]
                if touching:
                    other = touching[int(rng.integers(len(touching)))]
                    used.add(other)
                    mask = mask | raw[other]
                    if raw[other].sum() > raw[oid].sum():
                        oid = other                    # the mask is labelled by its larger part
            if kernel is not None:
                mask = cv2.dilate(mask, kernel) if rng.uniform() < cfg.bleed_probability else cv2.erode(mask, kernel)
            if mask.sum() < min_px or rng.uniform() < cfg.miss_probability:
                continue
            if rng.uniform() < cfg.split_probability:  # over-segmentation along the mask's long axis
                vv, uu = np.nonzero(mask)
                c = np.c_[uu - uu.mean(), vv - vv.mean()]
                axis = np.linalg.svd(c, full_matrices=False)[2][0]
                side = (c @ axis) > 0
                for part in (side, ~side):
                    m = np.zeros_like(mask)
                    m[vv[part], uu[part]] = 1
                    out.append((oid, m))
            else:
                out.append((oid, mask))
        return out
