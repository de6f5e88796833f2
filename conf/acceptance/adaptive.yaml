# Our acceptance rules (conceptgraphs_refobj/verify.py, rules 1-12); their settings are the
# `verify` node. The default.
_target_: conceptgraphs_refobj.verify.Adaptive
min_coverage: 0.15            # rule 2: the observation covers at least this share of the placed model
