# Snakemake 9 profile: run every job as a SLURM batch job.
#   snakemake --profile profiles/slurm [--configfile my_study.yaml]
# Needs `pip install snakemake-executor-plugin-slurm` (tested with 2.8.0 on slurm-wlm 22.05) and the
# project installed in the same Python on every compute node, with the project folder on a file
# system the nodes share. Each rule's `threads:` and `resources:` (mem_mb, runtime in minutes)
# become its sbatch request; the values below apply to rules that set none.
# Run snakemake itself on a login node (or inside a long, small allocation); it only submits.
executor: slurm
jobs: 100                        # jobs queued or running at once
latency-wait: 60                 # s to wait for outputs to appear on the shared file system
keep-going: true
rerun-incomplete: true
printshellcmds: true
retries: 1                       # resubmit a failed job once (node trouble, preemption)
max-jobs-per-second: 5
max-status-checks-per-second: 1
default-resources:
  mem_mb: 2000
  runtime: 30                    # minutes
  # slurm_partition: "<partition>"   # uncomment on clusters without a default partition
  # slurm_account: "<account>"       # and remove slurm-no-account below where accounts are required
# snakemake-executor-plugin-slurm settings (the --slurm-* options, without the dashes)
slurm-no-account: true           # submit without --account (clusters without accounting)
slurm-status-command: squeue     # 'sacct' needs slurmdbd accounting; 'squeue' works without it
                                 # (keep the cluster's MinJobAge >= a few minutes)
slurm-init-seconds-before-status-checks: 5
slurm-logdir: logs/slurm         # sbatch stdout/stderr, one file per job; kept on failure
slurm-keep-successful-logs: true
