# No coronagraph: plain imaging of the telescope pupil (no focal mask, no Lyot stop).
defaults:
  - svc
  - _self_
type: none
