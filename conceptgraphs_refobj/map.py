"""`python -m conceptgraphs_refobj.map dataset=DIR [stride=10] [voxel_size=0.02] out=MAP.pkl.gz [seed=0]`

Maps a Replica-layout sequence (masks from the simulated detector over its semantic mesh) or a
Redwood/Open3D-layout one (`trajectory.log`, class-agnostic depth-edge masks) with the embedded
ConceptGraphs-like mapper and saves the map in the ali-dev layout, ready for
`conceptgraphs_refobj.refine`.
"""

from __future__ import annotations

import sys
import time
from dataclasses import fields
from pathlib import Path

from .errors import RefobjError


def build_map(dataset: str | Path, out: str | Path, progress: bool = True, features: str = "sentence",
              **overrides) -> dict:
    """`features`: "sentence" (class names embedded by the offline text embedder) or "random"."""
    from .cli import as_type_of
    from .io.mapfile import MapFile, save_map
    from .io.replica import load_replica_sequence
    from .mapping.mapper import Mapper, MapperConfig

    known = {f.name: f.type for f in fields(MapperConfig)}
    unknown = set(overrides) - set(known)
    if unknown:
        raise RefobjError(f"unknown mapper option(s) {sorted(unknown)}; known: {sorted(known)}")
    cfg = MapperConfig(**{k: (as_type_of(overrides, k, getattr(MapperConfig(), k)) if isinstance(v, str) else v)
                          for k, v in overrides.items()})
    if (Path(dataset) / "trajectory.log").exists():  # Redwood/Open3D layout: no semantic mesh
        from .io.redwood import load_redwood_sequence
        from .mapping.mapper import DepthEdgeSegmenter

        seq = load_redwood_sequence(dataset)
        segmenter = DepthEdgeSegmenter(max_depth=cfg.max_depth)
    else:
        from .synth.detector import SimulatedDetector

        seq = load_replica_sequence(dataset)
        segmenter = SimulatedDetector(seq, cfg)
    if features not in ("sentence", "random"):
        raise RefobjError(f"features must be 'sentence' or 'random', got '{features}'")
    embedder = None
    if features == "sentence":
        from .embed.sentence import SentenceEmbedder

        embedder = SentenceEmbedder()
    t0 = time.perf_counter()
    mapper = Mapper(seq, cfg, segmenter=segmenter, embedder=embedder)
    mapper.run(progress=progress)
    data = mapper.to_map()
    data["cfg"]["mapping_time_s"] = round(time.perf_counter() - t0, 3)
    data["cfg"]["feature_space"] = embedder.space if embedder is not None else "random-per-class"
    save_map(MapFile(data, "ali-dev"), out)
    return data


USAGE = "python -m conceptgraphs_refobj.map dataset=DIR out=MAP.pkl.gz [stride=10] [voxel_size=0.02] [mapper options]"


def main(argv: list[str] | None = None) -> int:
    from .cli import as_bool, parse_kv, run_command
    from .mapping.mapper import MapperConfig

    def body():
        known = {"dataset": None, "out": None, "progress": "true", "features": "sentence"}
        known.update({f.name: None for f in fields(MapperConfig)})
        args = parse_kv(argv, known, required=("dataset", "out"))
        dataset, out = args.pop("dataset"), args.pop("out")
        progress = as_bool(args, "progress")
        args.pop("progress")
        features = args.pop("features")
        try:
            data = build_map(dataset, out, progress=progress, features=features, **args)
        except FileNotFoundError as exc:
            raise RefobjError(str(exc)) from None
        names = [o["class_name"] for o in data["objects"]]
        print(f"wrote {out}: {len(names)} objects ({', '.join(sorted(set(names)))}) in "
              f"{data['cfg']['mapping_time_s']} s")
        return 0

    return run_command("map", USAGE, body)


if __name__ == "__main__":
    sys.exit(main())
