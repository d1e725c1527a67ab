# Scalar vortex coronagraph: one phase screw exp(i l theta) for both polarisations.
type: svc
# Topological charge l (paper: 2).
charge: 2
# Finest focal sampling of HCIPy's multi-scale vortex (q = 32 matches q = 1024 to 4e-8 of the peak).
vortex_q: 32
# Lyot stop (the paper gives none; a METIS-like choice), in units of the pupil diameter D.
lyot:
  # Outer diameter / D.
  outer_diameter: 0.91
  # Inner (central obscuration) diameter / D.
  inner_diameter: 0.33
  # Each spider is widened by this much (in D) in the stop.
  spider_oversize: 0.025
