# @package _global_
# The paper's FPFH configuration at voxel_down_sample 0.1: three tries, first fitness >= 0.7 wins.
defaults:
  - override /strategy@refine.strategy: paper
  - override /acceptance@refine.acceptance: threshold
method_name: fpfh_0.10
refine:
  strategy:
    voxel_sizes: [0.1]
