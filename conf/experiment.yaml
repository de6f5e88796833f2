# The paper's experiment grid (Table 1/2): scene x stride x method, each stage's output cached.
#
#   python -m conceptgraphs_refobj.experiment -m scene=room0_like,room2_like stride=1,4,8 \
#       method=baseline,fpfh_0.02,fpfh_0.10,ours
#   python -m conceptgraphs_refobj.aggregate work_dir=experiments
#
# Local parallel jobs: add hydra/launcher=joblib; a SLURM cluster: hydra/launcher=submitit_slurm
# (pip install 'conceptgraphs_refobj[cluster]'). Methods are conf/method/*.yaml.
defaults:
  - refine@refine: "on"
  - method: ours
  - _self_

scene: room0_like          # a synthetic scene name (rendered once), or a path to a Replica-layout folder
stride: 4                  # frame subsampling of the mapper
seed: 0
frames: 400                # synthetic scenes only: frames rendered ...
scale: 0.5                 # ... at this fraction of Replica's 1200x680
refs: null                 # reference library; null: the synthetic scene's refs/
gt: null                   # ground truth; null: the scene folder (Replica layout)
voxel_size: 0.02           # mapper voxel
eval_voxel: 0.02           # evaluation voxel (README, "Evaluation")
mapper: {}                 # further MapperConfig fields
work_dir: experiments      # cache of scenes, maps, refined maps, metrics and results (relative to the launch dir)
progress: false

hydra:
  run:
    dir: ${work_dir}/runs/${refobj.leaf:${scene}}_s${stride}_${method_name}
  sweep:
    dir: ${work_dir}/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}_${refobj.leaf:${scene}}_s${stride}_${method_name}
  job:
    chdir: false

refine:
  cache_dir: ${work_dir}/features   # reference features shared by every job
  progress: false
