# `po4ncpa train`: train an agent by interacting with the simulation.
defaults:
  - system
  - agent: po4ncpa_optical
  # this file's own values, then the experiment's (so an experiment can set train.* budgets)
  - _self_
  - experiment: null
  # messages to the console and to <run dir>/train.log (conf/hydra/job_logging/po4ncpa.yaml)
  - override hydra/job_logging: po4ncpa

train:
  # Training budget: stop after this many episodes ... (300 x 20 steps: 562 s on a 2-core CPU with
  # the defaults, the optical-model agent, 2026-12-21; the CNN agent (agent=po4ncpa) needs about
  # that many to beat open loop; the first agent.warmup_episodes are random commands, so a budget
  # inside them gives an agent that has not learnt anything)
  episodes: 300
  # ... or after this wall time in minutes (null: no time limit), whichever comes first.
  max_minutes: null
  # Keep the HDF5 files of this many most recent training episode chunks (0: keep none).
  keep_episode_files: 5
  # Episodes per HDF5 file.
  episodes_per_file: 10
  # Write the latest checkpoint every this many episodes.
  checkpoint_every: 5
  # Sub-environments run side by side (B); each episode still gets its own seeded screen.
  num_envs: 8
  # Redraw training_curve.png every this many episodes.
  plot_every: 10
  # Validation: every validate_every episodes (0: never) the policy, without exploration, runs
  # validate_episodes held-out episodes: episodes 90000, 90001, ... of the run's seed, never used
  # in training (episodes 0, 1, ...) nor in evaluation (po4ncpa evaluate: 100000, ...). Their
  # mean Strehl and median modal RMSE over frames 4..T go into train_log.csv (val_* columns)
  # and choose best.pt (under reward=dark_hole: the highest mean validation reward, val_reward).
  # A deterministic score: the same screens and noise every time.
  validate_every: 40
  validate_episodes: 8
  # Without validation, best.pt: the policy with the highest mean training Strehl over this
  # many consecutive post-warm-up episodes (noisy: exploration on, other screens each time).
  best_window: 10
  # PyTorch CPU threads (null: PyTorch's default, the number of cores).
  torch_threads: null
  # Progress: auto (a tqdm bar on a terminal, else lines), bar, lines (one line every
  # progress_every episodes, for logs), none.
  progress: auto
  progress_every: 10
  # Also write the columns of train_log.csv as TensorBoard scalars into <run dir>/tensorboard/
  # (needs the tensorboard package: pip install -e ".[tensorboard]").
  tensorboard: false
  # Run directory outside Hydra (tests, scripts); null: Hydra's output directory.
  run_dir: null
  # Same as the top-level `resume` (kept for scripts that call po4ncpa_cli.commands.train.run).
  resume: null
  # With init=<run>: its checkpoint to start from (latest | best) and whether its replay
  # buffer (the episodes of the old system) comes along.
  init_checkpoint: latest
  init_replay: false

# Fine-tune: start from the networks (and action scale, and episode count: no new warm-up) of
# the train run in this directory instead of fresh ones, on whatever system this config describes
# (e.g. po4ncpa train init=<run> coronagraph.lyot.rotation_deg=3 dm.gain=0.9 train.episodes=60).
# Its networks must fit: the same image size, mode count and network layout (checked, one line).
# Optimisers start afresh. The run records it in .hydra/config.yaml and init.json.
init: null

# Training runs on the batched torch engine (B = train.num_envs wavefronts at once; matched to the
# HCIPy reference to ~1e-5 of the PSF peak), the engine `po4ncpa evaluate` uses too. sim.engine=hcipy
# trains on the reference engine.
sim:
  engine: torch

# Continue the train run in this directory from its latest checkpoint: `po4ncpa train resume=<dir>`
# reuses that run's own overrides (.hydra/overrides.yaml) and writes into <dir>; add only what
# changes, e.g. a larger train.episodes. The system, agent and seed must stay the same (checked).
# A run relaunched into a directory that holds a checkpoint (hydra.run.dir=<dir>, as a SLURM
# requeue does) resumes automatically. Either way no episode is lost or repeated: the model,
# optimisers, replay buffer, episode counter and random generators all come back.
resume: null

hydra:
  # The log file in the run directory is <subcommand>.log.
  job:
    name: train
  # The run directory: named by coronagraph, NCPA mode and time.
  run:
    dir: outputs/train/${coronagraph.type}_${ncpa.mode}/${now:%Y-%m-%d_%H-%M-%S}
