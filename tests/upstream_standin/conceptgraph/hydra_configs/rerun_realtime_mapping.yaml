# Stand-in for upstream's config (its defaults list flattened); `input_map` replaces the frame loop.
defaults:
  - _self_
input_map: ???
exp_out_path: ???
exp_suffix: r_mapping
downsample_voxel_size: 0.01
save_pcd: true
save_json: true
