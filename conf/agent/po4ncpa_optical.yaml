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
  # Dynamic NCPA: the DM's stroke alone clips the command (a frozen flow carries a mode beyond 5
  # of its frame-0 RMS within one 600-frame episode in 13 % of (screen, mode) pairs).
  stroke_clip_dynamic: true
# Commands up to 5 action-scale units per mode in static NCPA (the CNN agent's 2.5 clips an NCPA
# mode beyond 2.5 standard deviations, ~40 % of the episodes in one of 54 modes; behind the VVC the
# DM's stroke alone gave 99.31 % against 99.40 %, docs/learning.md). null: the stroke alone.
max_command: 5.0
