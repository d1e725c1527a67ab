# `po4ncpa inspect`: figures and numbers of the optical system before any training.
defaults:
  - system
  - _self_

inspect:
  # Number of seeded static screens for the printed statistics.
  screens: 20

hydra:
  run:
    dir: outputs/inspect/${coronagraph.type}/${now:%Y-%m-%d_%H-%M-%S}
