# FPFH and PREDATOR, tried in that order (the paper's "combined": every configuration in turn).
# Each member keeps its own settings and voxel sizes: registrar.fpfh.*, registrar.predator.*.
defaults:
  - /registrar@fpfh: fpfh
  - /registrar@predator: predator
  - _self_

members: [fpfh, predator]
