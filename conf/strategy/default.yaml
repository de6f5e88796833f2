# Our default: the best plausible hypothesis over the schedule (verify.py's adaptive rules),
# a first look at every pair, early exit on consensus, turned alternates as rivals.
_target_: conceptgraphs_refobj.strategy.Strategy
mode: best_of
retries: 3
stop_quality: 0.95            # a plausible result this good is not improved on (its turned rivals are still measured)
voxel_sizes: null             # null: the registrar's voxel_size list
voxel_mode: relative          # voxel sizes are for a 1 m reference, scaled by its largest extent
min_voxel: 0.015              # ... and clipped to this range (m)
max_voxel: 0.12
consensus_stop: true          # stop once two plausible attempts place the same shape
alternates: true              # also refine the best hypothesis turned 90/180/270 deg about the vertical ...
slides: 0.25                  # ... and, when plausible and the model is long (1.25x longer than wide), slid a quarter of its length both ways
screen: true                  # one registration per pair first; pairs it rules out (far too small a part) stop
