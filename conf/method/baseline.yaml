# @package _global_
# Baseline ConceptGraphs: the map as mapped, no refinement.
method_name: baseline
refine:
  enabled: false
