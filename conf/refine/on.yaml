# Stage settings. In a host app: `+refine=on`; here they are the app's root.
defaults:
  - /registrar@registrar: fpfh
  - /strategy@strategy: default
  - /acceptance@acceptance: adaptive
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
duplicate_max: 0.5            # a placement overlapping a better one this much is the same object
absorb: true                  # fragments and duplicates of a completed object go into it (removed; edges remapped)
absorb_min: 0.8               # ... when at least this share of their points lies on the placed model
split: true                   # a segment larger than its reference (floor, a neighbour fused in) is placed on
                              # the part the model explains; the rest stays a map object (record: splits)
rest_pass: true               # the references still unplaced are tried on those rests (record: rest_of) ...
rest_unexplained: true        # ... and on the part of a segment its placement leaves unexplained, which becomes
                              # an object of its own only where one of them is placed (record: split.unexplained) ...
rest_contact_max: 0.12        # ... if it touches at most this share of the explained points (a neighbour; what a
                              # look-alike model leaves of its own object lies all along it: 17-54 %)
dataset: null                 # posed RGB-D frames of the map (Replica or Redwood layout): free-space check
progress: true
summary_refusals: 3           # refused candidates the printed summary names per reference, the nearest
                              # misses (quality x coverage) first (-1: all); every refusal is in the output's record
cache_dir: null               # folder for reference features on disk (keyed by content + parameters)
use_host_clip: true           # host pipelines: embed labels with the host's loaded CLIP (on its device), not refine.embedder
workers: auto                 # processes registering candidate pairs in parallel (same map for any count): a number,
                              # or auto: the usable cores for a run of 24 pairs or more under python -m conceptgraphs_refobj.<job>
                              # (anywhere else, a script or a live host, one process)
# host pipelines only (the refine app has its own render=/obj_json= paths):
render_png: false             # write exps/<suffix>/refine_before_after.png (top + perspective, before/after)
rerun:                        # rerun-sdk logging (pip install 'conceptgraphs_refobj[viz]')
  enabled: false
  save: null                  # .rrd path; null: exps/<suffix>/refine.rrd
  spawn: false                # also open a viewer

matcher:
  feature: auto               # auto | clip | text | none (auto: clip when the embedder shares the
                              # map's space, else text, else geometry only when the map has no text)
  window: 0.1                 # text: candidates within this of the reference's best match in the map
  clip_window: 0.03           # clip: the same, on CLIP's compressed image-text scale
  strong_similarity: 0.75     # text: at least this is a candidate whatever the window says
  min_similarity: 0.35        # text rule floor (cosine): nothing unrelated
  clip_min_similarity: 0.2    # clip rule floor (cosine, image vs "an image of {label}")
  margin: 0.02                # must beat every other reference label by this much
  top_k: null                 # max candidates per reference (null: no limit)
  use_captions: true
  map_feature_space: open_clip:ViT-H-14:laion2b_s32b_b79k
  size_tolerance: 0.25        # candidate extents <= reference extents * (1 + tol) + abs
  size_abs_tolerance: 0.05
  min_extent_ratio: 0.2       # candidate's largest extent >= ratio * reference's
  min_points: 30
  split_max_ratio: 2.0        # oversize segments up to this x the reference's extents are split candidates
  words: true                 # words as a prior: synonyms (vocab.CONCEPTS) and detector confusions are candidates,
                              # generic names ("object", "furniture") are of unknown kind (judged strictly)
  unknown_k: 4                # objects no words name (generic names, unknown words): the best-sized few per reference
  geometry_k: 8               # geometry-only mode (every object is one no words name): the best-sized few per reference
  reserve_k: 4                # objects the words name otherwise: the best-sized few, tried for a reference nothing explains
  group_max: 3                # adjacent pieces (up to this many) registered as one object (1: no groups)
  group_gap: 0.25             # ... pieces within this of each other (m; real pieces part where nobody saw: a seat's underside)
  groups_per_ref: 6           # ... at most this many groups per reference, best-sized first

scorer:
  distance_factor: 2.0        # inlier distance to the model surface = factor * observed spacing / 2
  min_distance: 0.015         # allowance for sensor noise and map misalignment (m)
  max_distance: 0.1
  loose_fraction: 0.05        # quality tolerance: 5 % of the reference's size (look-alike models) ...
  loose_max: 0.15             # ... at most this (m), never below the inlier distance

# Acceptance settings (verify.py's rules, `acceptance=adaptive`). Every rule is relative to what the pair
# measures; the values below were chosen on dense synthetic maps, a real ScanNet scan with
# Scan2CAD look-alike models and exact references together (docs/ARCHITECTURE.md).
verify:
  min_quality: 0.5            # most of the observation explained at the loose tolerance
  support: true               # a standing model must rest on a horizontal surface (maps with a floor)
  min_support: 0.1            # ... with at least this share of its lowest band
  max_below_floor: 0.05       # share of the model allowed under the floor plane
  collision_max: 0.2          # share of the model allowed on other solid objects
  free_space_max: 0.05        # share of the model allowed where cameras saw through (with `dataset`)
  max_tilt: 10.0              # degrees off upright, for references that declare their `up` axis
  ambiguity_ratio: 1.5        # a different pose must leave >= 1.5x the unexplained share ...
  ambiguity_margin: 0.02      # ... plus this, or the pose is ambiguous and not placed
  exact_ratio: 3.0            # unexplained share <= 3x the reference's best match ...
  exact_floor: 0.1            # ... or this: exact references do not sit on look-alikes
  whole_cover: 0.8            # a pair covering this much of its model (seen nearly whole) is measured against ...
  best_min_cover: 0.5         # ... a best on a pair covering at least this share of its coverage (not a patch)
  split_min_claim: 0.4        # split: the model's box must hold at least this share of the segment ...
  split_attached_max: 0.1     # ... and at most this share of the rest may continue the claimed part
  split_min_rest: 30          # ... (fewer such points are noise at the model's box: matcher.min_points drops such rests)
  split_contact_max: 0.03     # ... unless it touches at most this share of the claimed points: a fused neighbour, split off
  strict_min_coverage: 0.4    # pairs without words (generic names, reserve, geometry-only): coverage at least this ...
  strict_min_extent: 0.6      # ... the observation spans this share of the placed model's width (maps with a floor) ...
  strict_exact_ratio: 1.5     # ... and explains its object about as well as the reference's best (1.5x unexplained)
  copy_ratio: 1.2             # a copy leaves at most 1.2x (+ ambiguity_margin) the unexplained share of the placement it copies,
  copy_coverage: 0.5          # ... with at least this share of its model coverage
  copy_min_quality: 0.7       # ... and only of a placement that explains its object at least this well (else a look-alike)
  reserve_min_coverage: 0.4   # a reserve pair (the words name another kind) covers at least this much of the model
  colour_ratio: 2.0           # with colours on both sides: a placement's colour difference at most 2x ... (0: off)
  colour_margin: 0.1          # ... or 0.1 more than another object this reference explains credibly
  twin_tol: 0.02              # references that are one shape at two sizes (surfaces this close, each scaled to a unit box) ...
  twin_margin: 0.05           # ... the one standing this much closer (m) to an observation's height takes it (0: off)
