# @package _global_
# The paper's SVC experiment with dynamic NCPA (Sec. 3.2). For both subcommands:
#   po4ncpa train experiment=paper_svc_dynamic       # the run's config records the system
#   po4ncpa evaluate run=<that run directory>          # rebuilt from the run, eval=quick | paper
# `make paper-figures` trains, evaluates and reports all four experiments. The budget below is
# the default scale: 20 minutes of training per experiment on any machine (fewer episodes where
# it is slower or shared); SCALE=paper replaces it with a fixed episode count (Makefile).
defaults:
  - override /coronagraph: svc
  # The relative dynamics loss (conf/agent/po4ncpa_svc.yaml); agent=... on the command line wins.
  - override /agent: po4ncpa_svc
  - override /ncpa: dynamic

train:
  # The default scale's budget: 20 minutes of wall time (the episode count is only a cap).
  episodes: 5000
  max_minutes: 20
  # Episodes collected side by side (the batched torch engine simulates them at once).
  num_envs: 8
  # latest.pt (~90 MB once the replay buffer is full) every 40 episodes, not after every batch.
  checkpoint_every: 40

sim:
  engine: torch
