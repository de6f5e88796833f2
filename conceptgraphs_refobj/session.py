"""One refine session: stage -> apply (around the driver's load and save), the same for every driver.

The refine command (`refine.py`), the embedded pipeline (`pipeline.py`), the host hooks
(`host.py`), the experiment grid (`experiment.py`) and the benchmarks build a
`RefineSession` from a stage node and call one of its two entry points:

* `refine_map(mapfile)`: a loaded map -> (refined `MapFile`, report), the input untouched (the
  drivers load and save it with `io.mapfile`: they differ in where the map comes from and goes);
* `refine_live(objects)`: a host's live object list, edited in place (no object removed).

The voxel the refined objects are resampled at is decided in one place (`map_voxel`): the
stage's `output_voxel_size`, else the map's own `downsample_voxel_size`, else
`fallback_voxel_size` (conf/refine/on.yaml).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)


@dataclass
class RefineSession:
    node: object          # the composed stage node (DictConfig)
    stage: object         # stage.RefineStage
    library: object       # domain.ReferenceLibrary

    @classmethod
    def from_config(cls, node, refs_dir=None, embedder=None, library=None) -> "RefineSession":
        """The stage and the reference library (`refs_dir`, or an already loaded `library`) of a
        stage node; `embedder` lets a host hand over its loaded CLIP (or a pipeline its text model)."""
        from .config import build_stage, load_stage_library, resolve_path

        if library is None:
            library = load_stage_library(node, resolve_path(refs_dir))
        return cls(node, build_stage(node, embedder=embedder), library)

    # -- decisions every driver shares ---------------------------------------------------
    def map_voxel(self, mapfile=None, known: float | None = None) -> float:
        """`known` (a host's `downsample_voxel_size`), else the map's cfg, else the fallback."""
        fallback = float(self.node.get("fallback_voxel_size", 0.01))
        if known:
            return float(known)
        if mapfile is not None:
            return mapfile.voxel_size(fallback)
        return fallback

    def views(self, sequence):
        """`context.Views` of a posed RGB-D sequence (a loaded one, or a folder in either
        layout) for the free-space check, when the acceptance rules use it; else None."""
        if sequence is None or not self.stage.verifier.policy.free_space:
            return None
        from .context import Views

        if isinstance(sequence, (str, Path)):
            from .io.sequence import load_sequence

            sequence = load_sequence(sequence)
        views = Views.from_sequence(sequence)
        log.info("free-space check against %d frames of %s", len(views), getattr(sequence, "root", "the sequence"))
        return views

    # -- the three entry points -----------------------------------------------------------
    def refine_map(self, mapfile, views=None, map_voxel: float | None = None):
        """(refined MapFile, RefineReport); `mapfile` is left untouched."""
        from .io.mapfile import apply_report

        report = self.stage.run(mapfile.scene_objects(), self.library,
                                map_voxel=self.map_voxel(mapfile, map_voxel), views=views)
        return apply_report(mapfile, report), report

    def refine_live(self, objects, map_voxel: float | None = None):
        """A host's live list (open3d `pcd`, torch `clip_ft`), edited in place: placements
        written, split rests appended. Fragments are not absorbed: the host's own edge map
        indexes the list, so no object may be removed. `workers: auto` registers in the host's
        process. Returns the report."""
        from .io.live import apply_in_place, scene_objects_from_live

        # for this call only: no absorb, and `workers: auto` stays in the host's process (a
        # pool of spawned processes imports the host's main module; a number given is used)
        absorb, self.stage.absorb = self.stage.absorb, False
        workers = self.stage.workers
        if workers == "auto":
            self.stage.workers = 1
        try:
            report = self.stage.run(scene_objects_from_live(objects), self.library,
                                    map_voxel=self.map_voxel(known=map_voxel))
        finally:
            self.stage.absorb, self.stage.workers = absorb, workers
        apply_in_place(objects, report)
        return report
