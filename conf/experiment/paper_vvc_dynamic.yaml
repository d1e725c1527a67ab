# @package _global_
# The paper's VVC experiment with dynamic NCPA (Sec. 3.2). For both subcommands:
#   po4ncpa train experiment=paper_vvc_dynamic       # the run's config records the system
#   po4ncpa evaluate run=<that run directory>          # rebuilt from the run, eval=quick | paper
# `make paper-figures` trains, evaluates and reports all four experiments. The budget below is
# the default scale: at most 20 minutes of training per experiment on a 2-core CPU (fewer
# episodes where the machine is slower or shared); SCALE=paper replaces it (Makefile).
defaults:
  - override /coronagraph: vvc
  - override /ncpa: dynamic

train:
  episodes: 200
  max_minutes: 20
