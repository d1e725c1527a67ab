# Sequential phase diversity (po4ncpa_cli.agents.phase_diversity): a model-based controller with no
# training, the yardstick of every agent. At each frame, a maximum a-posteriori fit of the NCPA's
# modal coefficients to the last `window` frames through an optical model of the system
# (po4ncpa_cli.optics.model), the DM's known command changes between those frames being the
# diversity that tells the sign of the even modes behind a vortex; then the estimate is commanded.
# It uses a model of the optics (as fitting uses the truth), never the simulator's NCPA.
# Measured figures of each knob: docs/phase-diversity.md.
name: phase_diversity
# Frames per estimate (the last `window` frames and their DM commands); 0: every frame of the
# episode. 1 cannot tell an even mode's sign behind the VVC.
window: 3
# Weight of frame s of the window in the fit: frame_decay^(t - s) (1: all alike; below 1 the
# older frames, whose NCPA has moved on in dynamic NCPA, count less).
frame_decay: 1.0
# What the frames that left the window leave behind: false, nothing (each fit's prior is the
# NCPA's own statistics); true, their information linearised at the estimate when they left (a
# Gaussian prior, the window's sliding-window filter), moved one frame per frame by the NCPA's
# motion for dynamic NCPA (with `prediction: motion` by its motion model, whose one-frame error
# covariance times process_noise_scale is the process noise: a Kalman filter; otherwise an AR(1)
# per mode whose one-frame change is the RMS change over the prior's screens, its variance times
# process_noise_scale); auto: true with `prediction: motion`, else false. Needs window >= 1.
history: auto
process_noise_scale: 1.0
# Nuisance modes estimated beside the DM's (the next Noll indices, never commanded): the part of
# the aberration above the DM's modes otherwise biases the fit.
extra_modes: 66
# The model's fields: exact (propagates exp(i phi), as the simulator) | linear (first order in phi).
field_model: exact
# The fit per frame: `outer_iterations` times, the model's fields at the current estimate (K
# propagations per start: the expensive part), its Jacobian and Gauss-Newton matrix; then
# `iterations` Levenberg-Marquardt steps on the local model (those fields plus the field response
# times the change: first order in the change, cheap).
outer_iterations: 2
iterations: 8
# The same at an episode's first frame, and its starts (zero, and draws of the even part from 0.7
# times the prior).
first_outer_iterations: 4
first_iterations: 8
first_starts: 6
# Also start each frame from the previous estimate with its even radial-order part flipped (the
# VVC's sign ambiguity); the start of lowest cost wins.
flip_restart: true
# A lost estimate: when the fit's reduced chi-square (weighted squared residual per pixel and
# frame; ~1 for a fit down to the photon noise) exceeds this, the first frame's starts run again on
# the window and the better fit is kept (0: never).
restart_chi2: 4.0
# Gaussian prior per mode: its RMS over `prior_screens` NCPA screens of the model system (a seed
# stream of its own, never a training or evaluation screen), times `prior_scale`.
prior_screens: 64
prior_scale: 1.0
# A known probe added to the command on the even modes (random signs, this RMS over them in nm),
# its sign alternating every frame: diversity where the DM would barely move (dynamic NCPA in
# steady state). 0: none. Its Strehl cost is (2 pi probe / lambda)^2 (20 nm: 1.3e-4 at 11 um).
probe_nm: 0.0
# Command = gain x (estimate) + (1 - gain) x (command on the DM); 1 commands the estimate.
gain: 1.0
# Prediction against the one-frame delay: none | linear (the estimate plus the least-squares slope
# of the last `prediction_frames` estimates times the lead: one frame plus the window's mean age) |
# motion (dynamic NCPA: a model of the NCPA's motion, linear maps of its modal coefficients
# fitted on `motion_sequences` frozen-flow sequences of `motion_frames` frames of the model
# system, a seed stream of their own: each frame of the window is fitted as that motion of the
# newest frame's NCPA, and the command is its one-frame prediction) |
# auto (motion for dynamic NCPA, linear if window is 0; none for static).
prediction: auto
prediction_frames: 8
motion_sequences: 4
motion_frames: 400
# The controller's model system: the simulated system with these keys replaced, so that a model
# can be wrong on purpose, e.g. `+agent.model_system.dm.gain=1.0` on a system with dm.gain=0.9.
# Sections: telescope, coronagraph, dm, camera, ncpa (the prior's statistics).
model_system: {}
# A learned estimator (a file of `python -m po4ncpa_cli.tools.train_estimator`, a CNN trained in
# simulation on the optical model of the same system with its extra_modes): null, none. Its
# estimate of each frame's NCPA from that frame, the one before and the DM's shape change between
# them (up to the even modes' common sign: the estimate and its twin) is used as `estimator_use`:
# start, two more starts of every frame's fit and of a lost fit's restart (the start of lowest
# cost wins); alone, the one of the two whose model images fit the last two frames best,
# commanded with no fit; lead, that one where the network's estimated residual exceeds lead_rad
# radians RMS (beyond the fit's basin: the closed loop brings the residual into it), the fit
# elsewhere.
estimator: null
estimator_use: lead
lead_rad: 0.15
# The guard: an episode whose frames have been brighter (total raw contrast: a coronagraph's leak
# grows with the residual) than its first frame, taken with the DM flat, for this many frames in a
# row has lost its fit: the DM goes flat (open loop), its window and history are forgotten and
# the fit starts again from the next frame. 0: no guard.
guard_frames: 3
