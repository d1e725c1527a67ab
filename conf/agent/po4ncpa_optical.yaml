# PO4NCPA whose dynamics model is the optics, calibrated from its own episodes
# (po4ncpa_cli/agents/po4ncpa_optical.py):   po4ncpa train agent=po4ncpa_optical ...
# Every key not set here is po4ncpa.yaml's; the CNN keys (network, dynamics_*) are not read.
defaults:
  - po4ncpa
  - _self_

dynamics: optical
# Calibrations in the ensemble (each on its own bootstrap resample of the episodes).
ensemble_size: 3
# Random commands of the first episodes: the calibration's diversity.
warmup_episodes: 8
h_min: 1
h_max: 3
policy_iters: 5
# The policy starts as the phase-diversity controller's command; no prior on the command.
command_penalty: 0.0
# The policy is a modal linear predictor (policy_estimates weights per mode, starting at the
# phase-diversity command): a prediction coefficient of ~1 is reached in a few hundred steps at
# this rate, not at the CNN's 3e-4.
policy_lr: 3.0e-3
# Warm-up probes of at least 100 nm RMS per mode: the calibration's diversity in the weak modes too.
optical:
  warmup_floor_nm: 100.0
  # One calibration, on the warm-up's probes (closed-loop episodes barely move the DM, so a later
  # fit on them has little to tell the gains of the weak modes apart).
  calibrate_every: 0
# The command is clipped only by the DM's stroke (dm.max_command_m), like the phase-diversity
# controller's: it is the observer's estimate, not a runaway risk, and a clip in action-scale
# units (the RMS of each mode's NCPA at frame 0) cut a dynamic NCPA, whose modes drift beyond 5 of
# those units (the former clip) within one 600-frame evaluation episode in 13 % of (screen, mode)
# pairs (docs/learning.md).
max_command: null
