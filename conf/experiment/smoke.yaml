# @package _global_
# Smoke test: the whole chain (train, evaluate, report) end to end in well under a minute on a
# 2-core CPU. It checks that everything runs and that the files are there; its figures mean
# nothing (an agent of 6 episodes has barely left its random warm-up).
#   po4ncpa train experiment=smoke                # outputs/train/svc_static/<time>/
#   po4ncpa evaluate run=<that run> experiment=smoke   # its short evaluation protocol (below)
# or from Python (po4ncpa_cli.api, docs/api.md; examples/quickstart.ipynb):
#   from po4ncpa_cli import api
#   run = api.train("experiment=smoke"); summary = api.load_summary(api.evaluate(run, "experiment=smoke"))
# What makes it short: the tiny telescope (48 pupil pixels), 6 training episodes of 10 steps,
# 2 side by side on the batched torch engine, small networks and few updates (agent=po4ncpa_smoke),
# and an evaluation of 4 static episodes of 12 frames (or 1 dynamic one of 60). The system is
# otherwise the default (SVC, static NCPA, 54 modes, photon noise), so any coronagraph=, ncpa=, ...
# override applies.
defaults:
  - override /telescope: tiny
  # The agent at this size (conf/agent/po4ncpa_smoke.yaml); agent=<another> replaces it.
  - override /agent: po4ncpa_smoke

sim:
  engine: torch
  episode_steps: 10

train:
  episodes: 6
  num_envs: 2
  validate_every: 6
  validate_episodes: 2
  checkpoint_every: 6
  plot_every: 6
  episodes_per_file: 6
  keep_episode_files: 1

# Read by po4ncpa evaluate (experiment=smoke on its command line), never by the training.
eval:
  static:
    episodes: 4
    steps: 12
    discard: 3
  dynamic:
    episodes: 1
    steps: 60
    discard: 10
