# @package _global_
# Our default stage with the map repair off: no fragments absorbed, no oversize segment split
# (the grid's control row for the repair).
method_name: ours_norepair
refine:
  absorb: false
  split: false
