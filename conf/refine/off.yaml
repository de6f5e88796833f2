# The stage does nothing; the host pipeline runs unchanged. Every key of `on` is accepted
# (so `-m refine=on,off refine.refs=...` sweeps compose), but none is used.
defaults:
  - "on"
  - _self_

enabled: false
