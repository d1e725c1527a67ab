# PO4NCPA as published (paper Sec. 2.3, Table 1), as po4ncpa ran it before the learning study of
# docs/learning.md:   po4ncpa train agent=po4ncpa_paper ...
# Table 1: horizons (2, 4), 5 members, 8 dynamics and 5 policy iterations per episode, minibatch
# 64; the paper's state (o_t, o_{t-1}, a_{t-1}) and reward -||o||^2, with nothing against a
# runaway DM. Every key not set here is po4ncpa.yaml's (the same in both unless listed below).
defaults:
  - po4ncpa
  - _self_

ensemble_size: 5
h_min: 2
h_max: 4
dynamics_iters: 8
policy_iters: 5
minibatch: 64
# The paper's state and reward.
action_history: 1
policy_objective: squared
# Off, as before the study.
command_penalty: 0.0
disagreement_penalty: 0.0
clip_gradient: zero
network:
  conditioning: additive
  masked_output: false
