# `python -m conceptgraphs_refobj.evaluate pred=MAP.pkl.gz gt=GT [voxel_size=0.02] [out=metrics.json]`
pred: ???                 # a saved map (.pkl.gz), refined or not
gt: ???                   # .npz (points, instance, labels) or a Replica-layout scene folder
voxel_size: 0.02          # common voxel support (sparse scans want a coarser one)
out: null                 # optional JSON with every number
seed: 0                   # GT mesh sampling
exclude_classes: null     # null: vocab.STRUCTURAL_CLASSES (the grid uses the same); or a list of class names
exclude_pred_background: true   # drop map objects flagged is_background or named like an excluded class
min_frame_overlap: 0.1    # fraction of predicted voxels that must fall inside the GT's bounds
