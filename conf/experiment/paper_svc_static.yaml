# @package _global_
# The paper's SVC experiment with static NCPA (Sec. 3.1). For both subcommands:
#   po4ncpa train experiment=paper_svc_static       # the run's config records the system
#   po4ncpa evaluate run=<that run directory>          # rebuilt from the run, eval=quick | paper
# `make paper-figures` trains, evaluates and reports all four experiments. The budget below is
# the default scale (a few minutes of CPU per experiment); SCALE=paper replaces it (Makefile).
defaults:
  - override /coronagraph: svc
  - override /ncpa: static

train:
  episodes: 60
