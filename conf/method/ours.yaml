# @package _global_
# This project's default stage config (conf/refine/on.yaml): extent-relative FPFH voxels, best-of.
method_name: ours
