# PO4NCPA at the size of experiment=smoke (conf/experiment/smoke.yaml): the CNN agent
# (po4ncpa.yaml) with a random warm-up of 2 episodes, 2 dynamics models and small networks with
# few updates, so that the whole chain runs in well under a minute. Its figures mean nothing.
# experiment=smoke selects it; agent=<another> on the command line replaces it whole (e.g.
# agent=phase_diversity or agent=po4ncpa_optical at their own settings).
defaults:
  - po4ncpa
  - _self_

warmup_episodes: 2
ensemble_size: 2
action_scale_screens: 8
dynamics_iters: 2
policy_iters: 2
minibatch: 16
network:
  channels: [4]
  strides: [2]
  hidden: 32
