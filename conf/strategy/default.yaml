# Our default: best fitness over the schedule, early exit on a very good fit.
_target_: conceptgraphs_refobj.strategy.Strategy
mode: best_of
retries: 3
fitness_threshold: 0.9
stop_fitness: 0.95
voxel_sizes: null             # null: the registrar's voxel_size list
min_coverage: 0.15
