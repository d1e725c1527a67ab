# Vector vortex coronagraph, unpolarised light: the two circular polarisations see charges +l and
# -l; the image is the mean of the two (0.5 (I_{+l} + I_{-l}), equal to HCIPy's Jones path).
defaults:
  - svc
  - _self_
type: vvc
