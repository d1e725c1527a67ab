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
  # Sub-environments run side by side (B); each episode still gets its own seeded screen.
  num_envs: 1
  # Redraw training_curve.png every this many episodes.
  plot_every: 10
  # best.pt: the policy with the highest mean training Strehl over this many consecutive
  # post-warm-up episodes.
  best_window: 10
  # PyTorch CPU threads (null: PyTorch's default, the number of cores).
  torch_threads: null
  # Progress: auto (a tqdm bar on a terminal, else lines), bar, lines (one line every
  # progress_every episodes, for logs), none.
  progress: auto
  progress_every: 10
  # Run directory outside Hydra (tests, scripts); null: Hydra's output directory.
  run_dir: null
  # Continue the run in this directory from its latest checkpoint (same seed and agent config).
  resume: null

hydra:
  # The run directory: named by coronagraph, NCPA mode and time.
  run:
    dir: outputs/train/${coronagraph.type}_${ncpa.mode}/${now:%Y-%m-%d_%H-%M-%S}
