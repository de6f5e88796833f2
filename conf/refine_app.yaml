# Primary config of `python -m conceptgraphs_refobj.refine map=IN.pkl.gz refs=DIR out=OUT.pkl.gz`.
# The stage settings (conf/refine/on.yaml) sit at the root here, so overrides read
# `registrar=fpfh`, `strategy=paper`, `seed=3`, `registrar.voxel_size=0.05`.
defaults:
  - refine@_here_: "on"
  - _self_

map: ???          # saved ConceptGraphs map (.pkl.gz), either layout
refs: ???         # folder holding refs.yaml
out: ???          # refined map, same layout as `map`, written atomically
overwrite: false  # allow out == map (the input is then replaced atomically)
render: null      # optional PNG path: before/after top and perspective views
obj_json: null    # optional scene-graph JSON (upstream's obj_json layout + reference metadata)
max_map_bytes: 4294967296   # refuse maps that decompress to more than this (4 GiB)
