"""The domain types every layer shares: what the stage reads (`SceneObject`, `Reference`,
`ReferenceLibrary`) and how a camera sees (`Camera`).

Plain data, no behaviour beyond small conveniences, no imports from this package: the file
formats (`io`) build these, the stage consumes them, the synthetic data (`synth`) produces them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class SceneObject:
    """Read-only view of one map object, as the stage needs it."""

    index: int
    object_id: str
    class_name: str
    captions: list[str]
    points: np.ndarray
    colors: np.ndarray | None
    clip_ft: np.ndarray | None
    is_background: bool = False
    usable: bool = True
    skip_reason: str = ""


@dataclass
class Reference:
    """One known object: its identity, metadata and geometry (points in model frame)."""

    id: str
    label: str
    file: Path
    points: np.ndarray
    colors: np.ndarray | None = None
    description: str = ""
    affordances: list[str] = field(default_factory=list)
    supported: bool = True      # stands on something (checked against the map's support surfaces)
    up: np.ndarray | None = None   # the model's up axis in its own frame (None: unknown)
    extra: dict = field(default_factory=dict)   # refs.yaml keys this package does not read, kept for users


@dataclass
class ReferenceLibrary:
    root: Path
    references: list[Reference]

    def __len__(self) -> int:
        return len(self.references)

    def __iter__(self):
        return iter(self.references)


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics and the depth PNG scale. Defaults: Replica's camera (1200 x 680,
    fx = fy = 600, cx = 599.5, cy = 339.5, depth scale 6553.5), as NICE-SLAM's and
    ConceptGraphs' Replica configs give it. Poses are camera-to-world, OpenCV axes."""

    width: int = 1200
    height: int = 680
    fx: float = 600.0
    fy: float = 600.0
    cx: float = 599.5
    cy: float = 339.5
    depth_scale: float = 6553.5

    def scaled(self, factor: float) -> "Camera":
        """The same field of view at `factor` times the resolution (for fast tests)."""
        w, h = int(round(self.width * factor)), int(round(self.height * factor))
        return Camera(w, h, self.fx * factor, self.fy * factor, (w - 1) / 2, (h - 1) / 2, self.depth_scale)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])
