# PREDATOR (learned overlap-aware features) + correspondence RANSAC + ICP. Needs torch.
# The shipped small model (weights: null) is WEAK: 0/20 normal-overlap and 1/20 low-overlap
# object-to-partial pairs registered vs FPFH's 16/20 and 4/20 (bench/predator_vs_fpfh.py); it
# makes this path runnable offline. For accuracy give official weights (registrar=predator_official).
# voxel_size may be one value or a list: one registrar per value (the paper's 2.5 cm and 8 cm).
# recipe auto: with weights: null (the shipped model) the settings left null below take our
# recipe (the values in the comments); with an official checkpoint (preset set) they take the
# official demo's recipe from predator_official.yaml. Set a value to override either recipe.
_target_: conceptgraphs_refobj.registration.predator.registrar.PredatorRegistrar
voxel_size: [0.025, 0.08]
weights: null                 # null: the shipped small model (registration/predator/weights/small_refobj.pt)
preset: null                  # only for official checkpoints: indoor | modelnet
recipe: auto                  # auto | ours | official
n_points: null                # points sampled per cloud by overlap x matchability (ours 1000, official 1000)
max_points: null              # cap per cloud fed to the network (ours 3000 as in training; official 30000)
mutual: null                  # mutual nearest neighbours in feature space (ours true; official false)
subsample: null               # level-0 grid subsampling (ours true; official auto: not when already at the voxel)
neighbor_limits: null         # per level (ours: the model's; official: calibrated on the pair)
ransac_distance_factor: null  # inlier distance = factor * voxel (both 2.0: 5 cm at 2.5 cm)
ransac_max_iteration: null    # both 50000
ransac_confidence: null       # < 1: RANSAC stops early once this confident (both 0.999)
edge_length_threshold: null   # both 0.9
icp_fine_voxel: 0.01
icp_max_iteration: 30
min_points: 20
device: cpu
threads: 1                    # torch threads for the forward pass (restored after); null: torch default
gravity: "off"                # off: 6-DoF | auto: 4-DoF (yaw + translation) when the map has a floor and the
                              # reference declares `up` | on: 4-DoF, refuse a pair without both up axes
gravity_max_tilt: 5.0         # 4-DoF: a final free ICP is kept when it stays this close to upright (deg; 0: never)
