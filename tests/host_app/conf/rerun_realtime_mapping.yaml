# A host-shaped config: mirrors the defaults list of ConceptGraphs' rerun_realtime_mapping.yaml
# (base, base_mapping, dataset, sam, classes, logging_level, _self_), flattened into one file.
defaults:
  - _self_

dataset_root: data
scene_id: room0
downsample_voxel_size: 0.01
dbscan_eps: 0.1
obj_min_points: 10
obj_min_detections: 3
stride: 10
exp_suffix: r_mapping
