# A Snakemake profile for a SLURM cluster (snakemake-executor-plugin-slurm, pinned in environment.lock):
#
#   python -m ulee_core.pipeline --preset paper -- --profile profiles/slurm      # or make reproduce-slurm
#
# Snakemake runs on the login node and submits one sbatch job per plan task, each asking for what the plan
# says (workflow/Snakefile, ulee_core.plans.RESOURCES and the --list estimates):
#   - runtime (-t, minutes): the task's estimated device-hours (estimates.estimate_hours);
#   - threads (--cpus-per-task), mem_mb (--mem) and gpu (--gpus): a training or evaluation job of the paper
#     preset asks for 1 GPU, 8 CPUs and 64 GB; the figures and Fig. 1 jobs for 1 CPU and no GPU.
# Dependencies, retries and resumption are Snakemake's: a job starts once the markers it needs exist; a job
# that failed or was killed (its marker missing) is submitted again on the next run, and its training run
# resumes from its last checkpoint. runs/ and results/ must be on a file system every node sees.
executor: slurm
jobs: 100                # jobs queued or running at once
latency-wait: 120        # seconds to wait for a job's outputs to appear on the shared file system
retries: 1               # a job that fails (a node lost) is submitted once more in the same run
rerun-incomplete: true   # what a killed job left half-written runs again (as workflow/profiles/default)
rerun-triggers: mtime    # a changed rule or its code never reruns finished training
seconds-between-status-checks: 60
default-resources:
  slurm_partition: "gpu"            # your cluster's GPU partition
  # slurm_account: "my-project"     # if your cluster needs one (otherwise the plugin asks sacctmgr)
set-resources:
  figures:
    slurm_partition: "cpu"          # drawing needs no GPU: your cluster's CPU partition
  # One training run over several hosts stays on JAX's distributed runtime, outside the plan's notebooks
  # (a notebook is one process): submit `python -m ulee_core.train --distributed ...` with srun on N nodes,
  # one process per node; jax.distributed.initialize() reads SLURM's variables (docs/reference.md).
  # A plan job can ask for more nodes like this (its notebook still uses the first):
  # pretrain_ulee_f_counts_4rooms_small_seed0:
  #   nodes: 2
  #   tasks: 2
