# `po4ncpa report run=<dir>`: the paper's figures, report.md, report.html and the time-averaged
# images as FITS (<eval dir>/fits/); over a directory of runs also index.md, index.html, index.csv.
#   run=<eval dir>         (holds summary.json): report of that evaluation;
#   run=<train run dir>    report of its latest evaluation (<run>/eval/<time>/);
#   run=<directory of runs> (e.g. outputs/paper): a report per run and an index.md beside them.
# Only reads the evaluation's files: no system config is needed.
defaults:
  - override hydra/job_logging: stdout
  - _self_

# Required: the directory to report on. `run=latest`: the evaluation under ./outputs whose
# summary.json was written last.
run: ???

report:
  # Figure formats: [png] or [png,pdf] (each PNG also as a PDF beside it, for papers).
  formats: [png]

# The report is written beside the evaluation's files; Hydra writes nothing of its own.
hydra:
  output_subdir: null
  run:
    dir: .
