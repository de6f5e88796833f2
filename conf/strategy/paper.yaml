# The paper's schedule (sec. 3.3): FPFH at 0.02 and 0.1, three tries each, the first result
# that passes wins. The paper's procedure is this with its rule, `acceptance=threshold`
# (fitness >= 0.7): `strategy=paper acceptance=threshold`.
_target_: conceptgraphs_refobj.strategy.Strategy
mode: first_accept
retries: 3
stop_quality: null
voxel_sizes: [0.02, 0.1]
voxel_mode: fixed
consensus_stop: false
alternates: false
slides: 0.0
screen: false
