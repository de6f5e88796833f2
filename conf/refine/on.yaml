# Stage settings. In a host app: `+refine=on`; here they are the app's root.
defaults:
  - /registrar@registrar: fpfh
  - /strategy@strategy: default
  - /embedder@embedder: sentence
  - _self_

enabled: true
refs: null                    # reference library folder (refs.yaml); the refine app sets it from refs=
seed: 0                       # every random step derives its seed from this
reference_density: 10000      # points sampled per m² of reference mesh surface ...
reference_max_points: 200000  # ... at most this many per model
reference_points: null        # or a fixed count per model
output_voxel_size: null       # null: the map's cfg.downsample_voxel_size ...
fallback_voxel_size: 0.01     # ... or this when the map has none
collision_max: 0.2            # reject if more of the placed model than this lies on other objects
duplicate_max: 0.5            # reject if it overlaps an accepted placement this much
progress: true
cache_dir: null               # folder for reference features on disk (keyed by content + parameters)
workers: 1                    # processes registering candidate pairs in parallel (same map for any count)
# host pipelines only (the refine app has its own render=/obj_json= paths):
render_png: false             # write exps/<suffix>/refine_before_after.png (top + perspective, before/after)
rerun:                        # rerun-sdk logging (pip install 'conceptgraphs_refobj[viz]')
  enabled: false
  save: null                  # .rrd path; null: exps/<suffix>/refine.rrd
  spawn: false                # also open a viewer

matcher:
  feature: auto               # auto | clip | text (auto: clip when the embedder shares the map's space)
  min_similarity: 0.75        # text rule floor (cosine)
  clip_min_similarity: 0.2    # clip rule floor (cosine, image vs "an image of {label}")
  margin: 0.02                # must beat every other reference label by this much
  top_k: null                 # max candidates per reference (null: no limit)
  use_captions: true
  map_feature_space: open_clip:ViT-H-14:laion2b_s32b_b79k
  size_tolerance: 0.25        # candidate extents <= reference extents * (1 + tol) + abs
  size_abs_tolerance: 0.05
  min_extent_ratio: 0.2       # candidate's largest extent >= ratio * reference's
  min_points: 30

scorer:
  distance_factor: 2.0        # inlier distance to the model surface = factor * observed spacing / 2
  min_distance: 0.015        # allowance for sensor noise and map misalignment (m)
  max_distance: 0.1
