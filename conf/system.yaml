# Shared by every subcommand: the optical system, camera, NCPA and simulation engine.
# Every key is documented here or in its group's file. Units are in the key names.
defaults:
  - telescope: elt
  - coronagraph: svc
  - ncpa: static
  # What the ELT adds to the NCPA: low-wind effect, pupil amplitude errors, AO residuals
  # (none: all off, the paper's system; elt_like: all three on).
  - aberrations: none
  # What the control loop minimises (sharpening: the paper's -||o||^2; dark_hole: a region).
  - reward: sharpening
  - _self_
  # Site settings (a SLURM launcher, a scratch output path, ...) in the git-ignored conf/local/:
  # `local=<name>` applies conf/local/<name>.yaml; $PO4NCPA_CONF_DIR/local/default.yaml applies to
  # every train, evaluate and inspect run without being named. See examples/local/README.md (copy
  # that folder to conf/local/).
  - optional local: null

# One seed fixes everything a po4ncpa command runs: NCPA screens, photon noise, network
# initialisation, exploration. A Gymnasium environment is seeded by reset(seed=...) instead
# (Gymnasium's convention); there this seed only picks the screens of the normalised action scale.
seed: 0
# Where tensors live: auto (cuda if available, else cpu) | cpu | cuda. Asking for cuda without a GPU is an error.
device: auto

dm:
  # Number of controlled modes: Zernike Noll first_noll .. first_noll + n_modes - 1,
  # orthonormalised over the pupil (coefficient vector norm = RMS OPD in metres).
  n_modes: 54
  # First Noll index (2 = tip; piston is never controlled).
  first_noll: 2
  # Stroke per mode: commands are clipped to +-max_command_m metres of RMS OPD.
  max_command_m: 2.0e-6
  # The shape the DM takes is its command times a gain per mode, gain * (1 + gain_rms * N(0, 1)),
  # the normal draws fixed by gain_seed: a DM miscalibrated against the simulation a policy was
  # trained on (e.g. dm.gain=0.9 for a 10 % gain error). 1 and 0: a perfect DM (the paper's).
  gain: 1.0
  gain_rms: 0.0
  gain_seed: 0

camera:
  # Focal-plane sampling in pixels per lambda/D. The paper's "8 px per lambda/D" is inconsistent
  # with its 33 x 33 image over +-5.5 lambda/D; 3 px per lambda/D gives exactly 33 x 33.
  pixels_per_lambda_d: 3
  # Half field of view in lambda/D (image spans +-field_lambda_d).
  field_lambda_d: 5.5
  # The star's flux entering the pupil: photons per frame, or its N-band magnitude. Zero point:
  # magnitude 1 gives 3.67e9 photons per frame (paper Table 1, mag_N = 1), and each magnitude
  # divides the flux by 10^0.4 (magnitude 0: 9.22e9). Give at most one of the two; neither
  # (null, null): magnitude 1.
  star_photons: null
  star_magnitude: null
  # Thermal background, photons per pixel per frame (paper Table 1).
  background_photons: 1.0e8
  # Photon (Poisson) noise on star + background. false gives noise-free images.
  noise: true
  # Subtract the known mean background from each frame (its shot noise stays).
  subtract_background: true
  # Frame rate in Hz: one environment step is 1 / frame_rate_hz seconds.
  frame_rate_hz: 10.0

sim:
  # Optical propagation engine: hcipy (reference, one wavefront at a time) | torch (batched).
  engine: hcipy
  # Steps per episode (paper: 20 for training and static evaluation).
  episode_steps: 20
  # How the torch engine propagates pupil field -> detector (po4ncpa_cli.optics.torch_engine):
  # lowrank (the default: a truncated SVD of the linear operator per charge, fastest measured),
  # dense (the full operator, ~2 GB at N = 128 for the VVC), transforms (batched HCIPy
  # multi-scale vortex transforms, no truncation).
  torch_method: lowrank
  # lowrank only: keep the singular values above this fraction of the largest; images then
  # differ from HCIPy's by less than ~2 x this fraction of the PSF peak (rank 265 at 1e-5, N = 128).
  torch_rank_rtol: 1.0e-5

# The Gymnasium environments (po4ncpa_cli.make_env, gymnasium.make("po4ncpa/...")) only: the CLI's
# own agents and evaluations ignore this section.
env:
  # physical: actions in metres of RMS OPD per mode within +-dm.max_command_m, observations in
  # photons per pixel, shape (ny, nx). normalised: actions in [-1, 1] per mode and observations
  # with a channel axis (below), for off-the-shelf RL agents.
  spaces: physical
  # normalised: action +1 of mode i is action_range_std times the RMS of that mode's NCPA
  # coefficient (over action_scale_screens static screens of the `seed`'s own statistics stream,
  # never a training or evaluation screen); the command is then clipped to +-dm.max_command_m.
  action_range_std: 3.0
  action_scale_screens: 64
  # normalised: image = obs_scale * (frame - unaberrated noise-free frame) / off-axis PSF peak
  # (so 1 is a raw contrast of 1 / obs_scale).
  obs_scale: 100.0
  # normalised: the observation holds the last `frames` images as channels, (frames, ny, nx),
  # oldest first (the first frame of an episode is repeated before it). With commands > 0 it is a
  # Dict {"image": (frames, ny, nx), "commands": (commands, n_modes)} with the last commands in
  # action units, oldest first, the last row the command on the DM during the current frame
  # (zero before the episode's first command). The paper's state o_t, o_(t-1), a_(t-1) is
  # frames=2, commands=1: one frame alone is not a Markov state behind the VVC.
  frames: 1
  commands: 0

# Multirun (-m): one directory per job, named after its overrides (e.g. coronagraph=svc,seed=1).
hydra:
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.override_dirname}
  job:
    config:
      override_dirname:
        kv_sep: "="
        item_sep: ","
        # Site settings are not part of an experiment's name.
        exclude_keys: [local]
