# `po4ncpa train`: train an agent by interacting with the simulation.
defaults:
  - system
  - agent: po4ncpa
  - experiment: null
  - _self_

train:
  # Training budget: stop after this many episodes ...
  episodes: 50
  # ... or after this wall time in minutes (null: no time limit), whichever comes first.
  max_minutes: null
  # Keep the HDF5 files of this many most recent training episode chunks (0: keep none).
  keep_episode_files: 5
  # Episodes per HDF5 file.
  episodes_per_file: 10
  # Write the latest checkpoint every this many episodes.
  checkpoint_every: 5

hydra:
  # The run directory: named by coronagraph, NCPA mode and time.
  run:
    dir: outputs/train/${coronagraph.type}_${ncpa.mode}/${now:%Y-%m-%d_%H-%M-%S}
