# The paper's protocol (Sec. 3): static 500 episodes x 20 steps, the first 3 left out;
# dynamic 10 episodes x 5000 steps, the first 500 left out.
defaults:
  - quick
  - _self_
static:
  episodes: 500
  steps: 20
  discard: 3
dynamic:
  episodes: 10
  steps: 5000
  discard: 500
