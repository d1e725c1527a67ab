# @package _global_
# Multiruns (-m) submitted to SLURM through submitit, one array task per job:
#   po4ncpa train -m seed=0,1,2 coronagraph=svc,vvc local=slurm
# Needs the [slurm] extra: pip install -e ".[slurm]" (hydra-submitit-launcher, submitit).
# Replace every <...> below with your cluster's values (`sinfo -s` lists the partitions).
defaults:
  - override /hydra/launcher: submitit_slurm

hydra:
  launcher:
    # sbatch --partition / --account / --qos (null: the cluster's default).
    partition: <PARTITION>
    account: null
    qos: null
    # Wall time per job in minutes (sbatch --time). The paper's VVC runs took several days:
    # with max_num_timeout > 0 a job that hits it is requeued into the same directory and
    # `po4ncpa train` resumes from its last checkpoint, losing no episode.
    timeout_min: 720
    max_num_timeout: 3
    # Resources per job: one task, its CPU cores, GPUs and memory (GB).
    tasks_per_node: 1
    cpus_per_task: 8
    gpus_per_node: 1
    mem_gb: 32
    # At most this many jobs of the sweep run at once (SLURM array throttle).
    array_parallelism: 16
    # Shell lines run in the batch script before the job, e.g. activating the environment.
    setup:
      - source <PATH/TO/REPO>/.venv/bin/activate
    # Anything else sbatch accepts, e.g. {mail-user: you@example.org, mail-type: END}.
    additional_parameters: {}
