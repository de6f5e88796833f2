# PREDATOR (learned overlap-aware features) + correspondence RANSAC + ICP. Needs torch.
# voxel_size may be one value or a list: one registrar per value (the paper's 2.5 cm and 8 cm).
_target_: conceptgraphs_refobj.registration.predator.registrar.PredatorRegistrar
voxel_size: [0.025, 0.08]
weights: null                 # null: the shipped small model (registration/predator/weights/small_refobj.pt)
preset: null                  # only for official checkpoints: indoor | modelnet
n_points: 1000                # points sampled per cloud by overlap x matchability
max_points: 3000              # cap per cloud fed to the network (as in training)
mutual: true                  # mutual nearest neighbours in feature space
ransac_distance_factor: 2.0   # inlier distance = factor * voxel (official: 5 cm at 2.5 cm)
ransac_max_iteration: 50000
ransac_confidence: 0.999      # < 1: RANSAC stops early once this confident
edge_length_threshold: 0.9
icp_fine_voxel: 0.01
icp_max_iteration: 30
min_points: 20
device: cpu
threads: 1                    # torch threads for the forward pass (restored after); null: torch default
