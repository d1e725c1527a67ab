# Quick evaluation (the default): minutes per experiment on a 2-core CPU.
# static: `episodes` episodes of `steps` frames, each a new screen and a flat DM; dynamic: the same
# with a frozen-flow screen. Frame 0 of an episode is taken with the flat DM; frames
# t < discard are left out of every metric.
static:
  episodes: 50
  steps: 20
  discard: 3
dynamic:
  episodes: 4
  steps: 600
  discard: 100
# Seed of the evaluation screens and photon noise: null uses the run's seed. Episode k of the
# evaluation is episode first_episode + k of that seed, so with the default first_episode the
# screens are never those of training (which uses episodes 0, 1, 2, ...).
seed: null
first_episode: 100000
