# The paper's procedure (sec. 3.3): FPFH at 0.02 and 0.1, three tries each,
# first result with fitness >= 0.7 wins.
_target_: conceptgraphs_refobj.strategy.Strategy
mode: first_accept
acceptance: threshold
retries: 3
fitness_threshold: 0.7
stop_quality: null
voxel_sizes: [0.02, 0.1]
min_coverage: 0.0
voxel_mode: fixed
consensus_stop: false
alternates: false
screen: false
