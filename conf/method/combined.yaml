# @package _global_
# The paper's combined method: FPFH at 0.02 and 0.1, then PREDATOR at 0.025 and 0.08, three tries
# each, the first fitness >= 0.7 wins.
defaults:
  - override /registrar@refine.registrar: combined
  - override /strategy@refine.strategy: paper
  - override /acceptance@refine.acceptance: threshold
method_name: combined
refine:
  strategy:
    voxel_sizes: null          # each family at its own voxel sizes
  registrar:
    fpfh:
      voxel_size: [0.02, 0.1]
