# PREDATOR with an OFFICIAL checkpoint (prs-eth/OverlapPredator), the official demo's recipe:
#   python -m conceptgraphs_refobj.refine ... registrar=predator_official registrar.weights=PATH.pth
# `registrar=predator registrar.weights=PATH registrar.preset=indoor` uses the same recipe: the
# registrar applies the same recipe whenever `preset` is set (recipe: auto): its OFFICIAL_RECIPE holds
# the values below (tests/test_predator_parity.py keeps the two equal).
# Recipe (official conventions, see registration/predator/neighbors.py):
#  * preprocessing: grid cells anchored at floor(min / dl) * dl, barycentres and distances in
#    float32, neighbour lists padded only to the largest neighbourhood found (at most the limit);
#  * neighbour limits calibrated on the pair as the demo's calibrate_neighbors (keep ratio 0.8),
#    or given per level, e.g. neighbor_limits: [41, 38, 36, 35];
#  * no further level-0 subsampling of a cloud already at the voxel (subsample: auto), at most
#    30,000 points per cloud (the official loader's cap; the demo keeps all);
#  * 1000 points per cloud sampled by overlap x saliency, non-mutual feature matching,
#    RANSAC at 5 cm (2 x 2.5 cm), 50,000 iterations, confidence 0.999, edge length 0.9.
# Then the same ICP refinement as every registrar (the demo stops after RANSAC).
defaults:
  - predator
  - _self_

voxel_size: 0.025             # the official 3DMatch voxel
weights: null                 # set to the official checkpoint (e.g. weights/indoor.pth); null: the shipped
                              # small model under this recipe (only to try the recipe)
preset: indoor                # indoor | modelnet (the checkpoint's architecture)
recipe: official
n_points: 1000
max_points: 30000
mutual: false
subsample: auto               # true: always grid-subsample at the voxel; false: use the points as they are
neighbor_limits: null         # null: calibrated on the pair; or one limit per level
ransac_distance_factor: 2.0
ransac_max_iteration: 50000
ransac_confidence: 0.999
edge_length_threshold: 0.9
