# @package _global_
# Site settings applied to EVERY po4ncpa run on this machine (tests included) when this folder is
# $PO4NCPA_CONF_DIR/local/ (elsewhere, only when named: local=default). Keep it to settings that do
# not change results, e.g. where the runs go:
#
# hydra:
#   sweep:
#     dir: /scratch/${oc.env:USER}/po4ncpa/multirun/${now:%Y-%m-%d_%H-%M-%S}
#
# Launchers belong in a named file picked with `local=<name>` (slurm.yaml, workstation.yaml), so
# that a plain `po4ncpa ...` keeps running where it is typed.
{}
