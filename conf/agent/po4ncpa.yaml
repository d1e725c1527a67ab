# PO4NCPA (paper Sec. 2.3, Table 1): model-based RL with a CNN dynamics ensemble and a CNN policy
# trained by backpropagation through the frozen ensemble. See po4ncpa_cli/agents/po4ncpa.py.
name: po4ncpa

# ---- Paper, Table 1 ---------------------------------------------------------------------------
# Members of the dynamics ensemble.
ensemble_size: 5
# Imagined horizon H of each policy step, drawn uniformly in [h_min, h_max] (steps).
h_min: 2
h_max: 4
# Adam steps per collected episode (each member of the ensemble on its own minibatch).
dynamics_iters: 8
policy_iters: 5
# Minibatch size of both (samples per member for the ensemble).
minibatch: 64

# ---- Observation: o = obs_scale * T((I - I_ref) / P_offaxis) * mask ---------------------------
# T: linear (identity) or cbrt (signed cube root, reported for the paper; compresses the range).
obs_transform: linear
# Multiplies T(...) so that network inputs are O(1) (open-loop |I - I_ref| / P is ~1e-2).
obs_scale: 100.0
# Focal-plane mask radius in units of the image half width (1: inscribed disc, i.e. 5.5 lambda/D
# by default; pixels outside are zeroed in observations and predictions). null: no mask.
obs_mask_radius: 1.0

# ---- Actions ------------------------------------------------------------------------------------
# per_mode: command unit of mode i = RMS of its NCPA coefficient over action_scale_screens seeded
# screens. uniform: one unit for all modes (their RMS), the ablation reported to collapse.
action_scale: per_mode
action_scale_screens: 64
# The policy outputs an increment: a_t = leak * a_{t-1} + scale * delta, |delta_i| <= max_increment.
max_increment: 1.0
leak: 1.0
# Commands are clipped to +-max_command per mode (action-scale units) when acting and in imagined
# rollouts: an NCPA mode beyond 2.5 standard deviations is rare (1 %), and the clip stops a policy that
# exploits model errors from running the DM away. null (agent.dynamics=optical only): no clip but the
# DM's stroke, dm.max_command_m.
max_command: 2.5
# DM commands the networks read: 1 = paper's state (o_t, o_{t-1}, a_{t-1}) and dynamics
# inputs (a_t, a_{t-1}); 2 = also a_{t-2}, the command during o_{t-1} (as a_{t-1} - a_{t-2} with
# relative inputs; completes the sequential phase diversity: both images come with their commands).
action_history: 2
# How the commands enter the networks: relative (the dynamics reads the new command as the change
# a_t - a_{t-1}, and a_{t-1}; the images depend on the residual NCPA - command, so only changes
# matter) or absolute (a_t and a_{t-1} as they are). The same information either way.
command_inputs: relative

# ---- Exploration ----------------------------------------------------------------------------------
# First warmup_episodes training episodes: random absolute commands scale * N(0, warmup_std^2)
# (the ensemble first learns from commands that span the NCPA range; a policy acting on the
# ensemble of a few warm-up episodes runs the DM away).
warmup_episodes: 40
warmup_std: 1.0
# Afterwards: policy + scale * N(0, sigma^2) on the increment, sigma decaying linearly from
# explore_std to 0 over explore_decay_episodes episodes.
explore_std: 0.1
explore_decay_episodes: 200
# A persistent known probe, in training and evaluation alike (after the warm-up): every command
# gets an independent N(0, dither_std^2) offset per mode (action-scale units) that is not carried
# into the next command. The networks read the dithered commands, so two images always come with
# a known command change: the sign information of the VVC's even modes. Its cost: dither_std
# times the NCPA's RMS added in quadrature to the residual. 0: off. Measured (docs/learning.md,
# "More ablations"): 0.1 behind the VVC, 400 episodes: 90.22 % against 94.56 % without.
dither_std: 0.0

# ---- Learning -------------------------------------------------------------------------------------
# Dynamics loss: mse (PO4AO) or relative (||pred - y||^2 / (||y||^2 + relative_loss_eps), per sample).
dynamics_loss: mse
relative_loss_eps: 1.0e-3
# mlp decoder only: the dynamics net predicts o_{t+1} - o_t (true) or o_{t+1} itself (false).
residual_dynamics: true
dynamics_lr: 1.0e-3
dynamics_weight_decay: 0.0
policy_lr: 3.0e-4
# Gradient-norm clip (per ensemble member; PO4AO: 0.5). 0 or null: no clipping.
grad_clip: 0.5
# Imagined rollouts feed forward: mean (ensemble mean, PO4AO) or random_member (one member drawn
# per imagined step, PETS-style). random_member: the loss cannot profit from an error of the mean
# that no single member makes, and a policy step costs one member instead of five (half the
# training time per episode on a CPU).
rollout_model: random_member
# Weight of sum_h ||delta_h||^2 (action-scale units) in the policy loss (PO4AO: 1e-3 in simulation).
action_penalty: 0.0
# Weight of sum_h mean_i a_{h,i}^2 (the command itself, action-scale units) in the policy loss: a
# prior on the command (an NCPA mode is ~N(0, 1) in these units), against a DM that runs away.
command_penalty: 0.1
# Weight of sum_h ||std over the members of o_hat_h|| in the policy loss (pessimism where the
# ensemble disagrees, against a policy that exploits the models' errors), estimated from a second
# member drawn per imagined step (> 0 costs one more member forward per step). 0: off.
disagreement_penalty: 1.0
# Gradient of the +-max_command clip in imagined rollouts: zero (torch.clamp: a command on the
# clip gets no gradient, so nothing brings it back) or straight_through (clipped value, gradient
# as if unclipped).
clip_gradient: straight_through
# How each imagined frame's image energy ||o_hat||^2 enters the policy loss: squared (as it is,
# the paper's reward -||o||^2) or norm (its square root, ||o_hat||). A coronagraphic image is
# quadratic in a small residual phase, so ||o||^2 ~ phi^4 loses its gradient near convergence;
# ||o|| ~ phi^2 keeps it (same minimum).
policy_objective: norm
# Episodes the replay buffer holds (oldest replaced first); 90 kB per 20-step episode.
replay_capacity: 1000

# ---- Networks (dynamics members and policy share this shape, not weights) -------------------------
network:
  # 3x3 conv layers: output channels and strides (33 x 33 -> 17 x 17 -> 9 x 9 with [2, 2]).
  channels: [8, 16]
  strides: [2, 2]
  # Width of the fully connected bottleneck, where the command vectors join the image features.
  hidden: 128
  # How the command vectors join the image features at the bottleneck: additive (W_img x + W_v v)
  # or film (also multiplying them, (W_img x) * (1 + W_g v): a feature can then be the product of
  # an image change and a command change, which is where the VVC's sign information lies).
  conditioning: additive
  # Further hidden FC layers after the bottleneck.
  hidden_layers: 1
  # Dynamics decoder: quadratic (the image is the sum of squares of `fields` real focal-plane
  # fields linear in the latent, as a coronagraphic image is in the pupil phase; 4 = two complex
  # fields, enough for the VVC's two polarisations) or mlp (an FC layer to the pixels).
  decoder: quadratic
  fields: 4
  # The decoder predicts only the pixels inside the focal-plane mask (the others are zero anyway):
  # the same model at a fraction of the cost of its largest layer.
  masked_output: true

# ---- Dynamics model -------------------------------------------------------------------------------
# cnn: the ensemble of CNN models above (the paper's); optical: the optical model of the system,
# its DM gains and flux (and the Lyot stop's registration) calibrated from the agent's own episodes,
# an observer of the images (the phase-diversity controller's) as the policy's state
# (po4ncpa_cli/agents/po4ncpa_optical.py; its tuned settings: agent=po4ncpa_optical).
dynamics: cnn
# The system the optical model starts from: the simulated system with these keys replaced (what the
# instrument is believed to be), as agent=phase_diversity's model_system. Only dynamics=optical reads it.
model_system: {}
optical:
  # Estimates the policy reads: the latest (its residual) and the k - 1 changes before it.
  policy_estimates: 4
  # Episodes (the most recent) each calibration is fitted on; a member fits a bootstrap resample.
  calibration_episodes: 4
  # Fit the calibrations again every this many episodes after the first (at the warm-up's end); 0: once.
  calibrate_every: 40
  # L-BFGS iterations of a calibration (per member).
  calibration_iterations: 100
  # Frames per aberration block in the calibration's likelihood (the NCPA is one unknown per block):
  # null: the episode for static NCPA, 4 frames for dynamic. At least 2: one aberration per frame
  # absorbs any DM gain (a - g c = (a + d c) - (g + d) c), so the gains would not be fitted. With
  # the observer's motion model (dynamic NCPA) each frame of a block sees the block's last frame's
  # aberration moved back by that model.
  frames_per_aberration: null
  # Warm-up commands: warmup_std action-scale units per mode, but at least this RMS (nm) per mode: the
  # calibration's diversity (a weak mode's gain is not identifiable from commands of its own small RMS).
  warmup_floor_nm: 0.0
  # Also fit the Lyot stop's rotation and shift, once, at the first calibration (minutes).
  registration: false
  # Dynamic NCPA: clip the command by the DM's stroke alone (dm.max_command_m), not max_command:
  # the action scale is each mode's RMS at frame 0, and a frozen flow carries modes beyond 5 of
  # those units within one 600-frame episode (docs/learning.md).
  stroke_clip_dynamic: false
  # The observer's settings (keys of conf/agent/phase_diversity.yaml; it never commands: the policy
  # does; for dynamic NCPA its motion model predicts the NCPA the command will meet).
  observer: {}
