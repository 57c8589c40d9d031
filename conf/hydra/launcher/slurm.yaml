# SLURM through hydra-submitit-launcher (pip install 'lalo[slurm]'): one job per run of a multirun,
#   lalo-train -m hydra/launcher=slurm variant=lalo,fixed_offset_ref,fixed_offset_no_ref seed=1,2,3 resume=auto
# or   python experiments/ablation.py train <sweep dir> --launcher slurm
# Site settings go on the command line: hydra.launcher.partition=gpu hydra.launcher.account=me
# hydra.launcher.timeout_min=240 hydra.launcher.setup='["module load cuda"]'.
# A job that hits its time limit is resubmitted (max_num_timeout) and, with resume=auto, continues its
# run directory from the newest checkpoint; a finished run is never redone.
defaults:
  - submitit_slurm

timeout_min: 240            # one H100: ~0.7 s per iteration of 4096 envs x 24 steps (1500 iterations ~ 18 min)
nodes: 1
tasks_per_node: 1           # one lalo-train process per job (multi-GPU: torchrun, docs/multi_gpu.md)
gpus_per_node: 1
cpus_per_task: 8
mem_gb: 64
max_num_timeout: 3          # resubmissions after a time-out (safe: resume=auto)
array_parallelism: 9        # the 3 x 3 ablation at once where the cluster allows
partition: null
account: null
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
