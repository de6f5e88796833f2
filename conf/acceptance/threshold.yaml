# The paper's acceptance rule (sec. 3.3): fitness >= fitness_threshold and coverage >=
# min_coverage, with the collision check; nothing else. With strategy=paper it is the paper's
# whole procedure.
_target_: conceptgraphs_refobj.verify.PaperThreshold
fitness_threshold: 0.7
min_coverage: 0.0
