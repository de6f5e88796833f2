# FPFH + RANSAC + ICP (Open3D). voxel_size may be one value or a list: one registrar per value.
_target_: conceptgraphs_refobj.registration.fpfh.FPFHRegistrar
voxel_size: [0.04, 0.03, 0.05]   # tried in this order (m; with strategy.voxel_mode=relative: for a 1 m reference)
normal_radius_factor: 2.0
feature_radius_factor: 5.0
max_nn_normal: 30
max_nn_feature: 100
ransac_distance_factor: 1.5
ransac_max_iteration: 30000 
ransac_confidence: 0.999      # < 1: RANSAC stops early once this confident
edge_length_threshold: 0.9
mutual_filter: false          # mutual NN filtering lost correct matches on thin-walled meshes
icp_fine_voxel: 0.015
icp_max_iteration: 30
min_points: 20
icp_mode: coarse_to_fine      # or full: one ICP on full-resolution clouds (the naive recipe)
cache: true                   # reuse reference features across pairs and retries (false: recompute every attempt)
cache_dir: null               # null: the stage's cache_dir (reference features kept on disk there)
gravity: "off"                # off: 6-DoF | auto: 4-DoF (yaw + translation) when the map has a floor and the
                              # reference declares `up` | on: 4-DoF, refuse a pair without both up axes
gravity_max_tilt: 5.0         # 4-DoF: a final free ICP is kept when it stays this close to upright (deg; 0: never)
