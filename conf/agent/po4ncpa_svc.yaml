# The CNN agent for the scalar vortex: po4ncpa.yaml with the relative dynamics loss,
# which weights each frame by its own image energy, so the near-converged frames the policy needs
# count as much as the large warm-up ones. Measured in docs/learning.md ("More ablations"): SVC
# static, 400 episodes, seed 0: Strehl 98.93 % and median modal RMSE 140 nm against 98.25 % and
# 201 nm with the squared loss; behind the VVC the same change lost 3 pp (91.50 % against 94.56 %),
# so it is the CNN agent of the SVC experiments only (the presets train the optical-model agent).
#   po4ncpa train coronagraph=svc agent=po4ncpa_svc
defaults:
  - po4ncpa
  - _self_

dynamics_loss: relative
