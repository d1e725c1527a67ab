# @package _global_
# The paper's SVC experiment with static NCPA (Sec. 3.1). For both subcommands:
#   po4ncpa train experiment=paper_svc_static       # the run's config records the system
#   po4ncpa evaluate run=<that run directory>          # rebuilt from the run, eval=quick | paper
# `make paper-figures` trains, evaluates and reports all four experiments. The agent is PO4NCPA
# on the calibrated optical model (conf/agent/po4ncpa_optical.yaml, the default agent), 96
# training episodes (docs/learning.md); SCALE=paper replaces the count (Makefile). The CNN agent:
#   po4ncpa train experiment=<this> agent=po4ncpa_svc train.episodes=5000 train.max_minutes=20 train.validate_every=40
defaults:
  - override /coronagraph: svc
  - override /ncpa: static

train:
  # The default scale: 96 episodes (8 warm-up, the calibration, 88 closed loop) and a validation
  # every 48, best.pt the better of the two; at most 30 minutes of wall time.
  episodes: 96
  max_minutes: 30
  validate_every: 48
  # Episodes collected side by side (the batched torch engine simulates them at once).
  num_envs: 8
  # latest.pt every 40 episodes, not after every batch (~90 MB for the CNN agent's full replay).
  checkpoint_every: 40

sim:
  engine: torch
