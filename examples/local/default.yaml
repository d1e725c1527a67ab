# @package _global_
# Site settings applied to EVERY po4ncpa train, evaluate and inspect run on this machine (tests
# included) when this folder is $PO4NCPA_CONF_DIR/local/ (elsewhere, only when named:
# local=default). A subcommand's own values (train.yaml's train section, ...) win over it. Keep it
# to settings that do not change results, e.g. where the runs go:
#
# hydra:
#   sweep:
#     dir: /scratch/${oc.env:USER}/po4ncpa/multirun/${now:%Y-%m-%d_%H-%M-%S}
#
# Launchers belong in a named file picked with `local=<name>` (slurm.yaml, workstation.yaml), so
# that a plain `po4ncpa ...` keeps running where it is typed.
{}
