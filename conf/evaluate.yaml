# `po4ncpa evaluate run=<train run directory>`: the trained agent, the phase-diversity controller
# (a model of the optics, no training) and the three baselines (open loop, fitting, fitting +
# delay) on the same screens and noise seeds (paper Sec. 3).
# `po4ncpa evaluate run=none coronagraph=vvc ...`: no trained run; the controllers that need no
# training on the composed system (the agent too if it is one, e.g. agent=phase_diversity),
# written to outputs/evaluate/<coronagraph>_<mode>/<time>/.
#
# The system (telescope, coronagraph, NCPA, DM, camera, agent, seed) is the run's own, read back
# from <run>/.hydra/config.yaml. Overrides given here replace the run's values key by key
# (e.g. `sim.engine=torch`, `camera.noise=false`, `coronagraph=vvc`); the system defaults
# composed below only make those overrides type-checked and are otherwise unused. A trained
# agent's settings are those of its checkpoint: `agent...` overrides of such a run are refused.
# `experiment=...` is accepted (so one multirun can sweep the paper's experiments) but never
# changes the run's system: it selects `run` through the sweep, and an experiment's own `eval`
# block (e.g. experiment=smoke's short protocol) applies.
defaults:
  - system
  - agent: po4ncpa_optical
  - eval: quick
  - experiment: null
  - override hydra/job_logging: stdout
  - _self_

# The train run directory to evaluate (required): holds .hydra/config.yaml and the checkpoints.
# `run=latest`: the train run under ./outputs whose checkpoints/latest.pt was written last.
# `run=none`: no run; the system is composed from this command line.
run: ???

evaluate:
  # Controllers, in this order: `agent` is the run's trained agent (agent.name of the run);
  # the others need no training and are built from conf/agent/<name>.yaml: phase_diversity (a
  # model of the optics fitted to the last frames; its model is the simulated system) and the
  # baselines.
  controllers: [agent, phase_diversity, open_loop, fitting, fitting_delay]
  # Which checkpoint of the run loads the agent: best | latest, or a path. `best` falls back to
  # latest.pt (with a note) when the run was too short to have a best window.
  checkpoint: best
  # Propagation engine for the evaluation: torch (batched, the default: 4x faster than HCIPy on a
  # VVC static evaluation, over 10x on a dynamic one, 2 CPU cores; Strehl within 2e-4 percentage
  # point of it) | hcipy (the reference) | null (the run's sim.engine). sim.engine=... wins.
  engine: torch
  # Episodes simulated at once per controller (sub-environments = controllers x batch_episodes).
  batch_episodes: 25
  # Write report.md and its figures into the eval directory at the end.
  report: true
  # Print one progress line per this many seconds (0: only per batch).
  progress_every_s: 60
  # Where the evaluation is written: null = <run>/eval/<time>/; a path = that directory (created
  # if needed), e.g. on a scratch disk when the run is read-only or shared. Each batch of episodes
  # is saved as soon as it is simulated: if an evaluation was interrupted (Ctrl-C, SIGTERM,
  # SIGKILL, a time limit), the same command with evaluate.out_dir=<its directory> resumes it at
  # the first missing batch (the config must be the same; checked) and ends with the same files.
  out_dir: null

# Everything an evaluation writes goes to <run>/eval/<time>/ or evaluate.out_dir (its merged config.yaml and
# overrides.yaml included), so Hydra itself writes nothing: no run directory of its own, no
# .hydra/, logs to stdout. A mistyped run= thus creates nothing. A multirun (-m) leaves only
# Hydra's multirun.yaml (the sweep) and one empty folder per job under sweep.dir.
hydra:
  output_subdir: null
  run:
    dir: .
  sweep:
    dir: outputs/multirun/evaluate/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
