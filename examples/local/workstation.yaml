# @package _global_
# Multiruns (-m) in parallel processes on this machine (joblib):
#   po4ncpa train -m seed=0,1,2 coronagraph=svc,vvc local=workstation
# Same as `hydra/launcher=joblib hydra.launcher.n_jobs=2` on the command line.
defaults:
  - override /hydra/launcher: joblib

hydra:
  launcher:
    # Jobs at once (-1: one per CPU core). Each job also uses torch's own threads.
    n_jobs: 2
