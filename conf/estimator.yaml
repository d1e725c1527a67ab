# A learned NCPA estimator (po4ncpa_cli.estimation.learned), trained in simulation on the optical
# model of the system composed here (`python -m po4ncpa_cli.tools.train_estimator <system
# overrides> --out <file.pt>`), then used by agent=phase_diversity with agent.estimator=<file.pt>:
# the start of its fit (agent.estimator_use=start), or on its own (alone). Training samples come
# from the model and a seed stream of their own, never from a training or evaluation screen.
defaults:
  - system
  - _self_

estimator:
  # Nuisance modes estimated beside the DM's (the next Noll indices), as the fit's extra_modes:
  # a file is used by a controller whose agent.extra_modes is the same.
  extra_modes: 66
  # Aberrations: per mode, the model system's NCPA RMS (over prior_screens screens of its own
  # stream) times (r0_model / r0)^(5/6), r0 log-uniform in r0_range_m (the Kolmogorov scaling of
  # the phase variance, (D / r0)^(5/3)); a share `converged_share` of the samples instead at a
  # converged loop's residual: scale log-uniform in converged_scale times the model's RMS.
  prior_screens: 64
  r0_range_m: [10.0, 95.0]
  converged_share: 0.3
  converged_scale: [0.02, 0.5]
  # The frame before: the same residual plus a known DM shape change of scale (log-uniform)
  # change_scale times the sample's own, as a converging loop's commands; a share
  # `no_previous_share` without a frame before (an episode's first frame: flag 0, zeros).
  change_scale: [0.1, 2.0]
  no_previous_share: 0.2
  # Photon noise: the star's magnitude offset from the model system's, uniform in this range
  # (the frames are normalised by the star's known flux; only their noise changes).
  magnitude_offset: [-1.0, 7.0]
  # The network: conv channels and strides over the two frames (3 x 3 kernels, LeakyReLU), the
  # bottleneck width (the command change joins it by FiLM).
  channels: [16, 32, 64]
  strides: [1, 2, 2]
  hidden: 512
  # Training: noise-free images of `samples` aberrations (two exact propagations each), `epochs`
  # passes over them with fresh noise, Adam at `lr` (cosine decay), `minibatch` samples a step;
  # `validation_samples` more, never trained on, for the reported error.
  samples: 40000
  validation_samples: 2000
  epochs: 12
  minibatch: 128
  lr: 1.0e-3
  # The loss, up to the even modes' common sign: whitened (each mode's error in units of its own
  # RMS in the sample: every mode counts alike) | radians (the phase's relative squared error,
  # which tip-tilt dominates).
  loss: whitened
