# @package _global_
# The paper's PREDATOR configuration at voxel_down_sample 0.08: three tries, first fitness >= 0.7 wins
# (the shipped small model; docs/PREDATOR.md for its accuracy).
defaults:
  - override /registrar@refine.registrar: predator
  - override /strategy@refine.strategy: paper
  - override /acceptance@refine.acceptance: threshold
method_name: predator_0.08
refine:
  strategy:
    voxel_sizes: [0.08]
