# Primary config of the embedded realtime pipeline: `python -m conceptgraphs.slam.rerun_realtime_mapping`
# when upstream ConceptGraphs is not installed. Key names follow upstream's rerun_realtime_mapping.yaml;
# add the stage with `+refine=on` exactly as in upstream's app.
defaults:
  - _self_

dataset_root: data              # relative to where you run the command
scene_id: room0_like            # a Replica-layout folder under dataset_root
stride: 4                       # frame subsampling
downsample_voxel_size: 0.02
exp_suffix: r_mapping           # outputs: <dataset_root>/<scene_id>/exps/<exp_suffix>/
save_pcd: true                  # pcd_<exp_suffix>.pkl.gz
save_json: true                 # obj_json_<exp_suffix>.json
seed: 0
features: sentence              # object features: class names through the offline text embedder
progress: true
mapper: {}                      # further MapperConfig fields (miss_probability, erode_pixels, ...)
generate_missing:               # render the embedded synthetic scene when dataset_root/scene_id is missing
  enabled: true
  frames: 400
  scale: 0.5
  seed: 0
  refs: [chair, table, sofa]
