# Our default: best fitness over the schedule, early exit on a very good fit.
_target_: conceptgraphs_refobj.strategy.Strategy
mode: best_of
retries: 3
fitness_threshold: 0.9
stop_fitness: 0.95
voxel_sizes: null             # null: the registrar's voxel_size list
voxel_mode: relative          # voxel sizes are for a 1 m reference, scaled by its largest extent
min_voxel: 0.015              # ... and clipped to this range (m)
max_voxel: 0.12
min_coverage: 0.15
consensus_stop: true          # stop once two accepted attempts agree on the pose (within 2 deg / 2 cm)
consensus_rotation_deg: 2.0
consensus_translation: 0.02
