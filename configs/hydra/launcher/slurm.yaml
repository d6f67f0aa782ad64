# Slurm through the submitit launcher (pip install "torchvm[cluster]"):
#   python train.py -m hydra/launcher=slurm seed=0,1,2,3,4 experiment=laparoscopy_50
# one job per sweep point; set the partition and account of your cluster here or on the command line.
defaults:
  - submitit_slurm

timeout_min: 240
cpus_per_task: 4
tasks_per_node: 1
nodes: 1
mem_gb: 8
partition: null
additional_parameters: {}
array_parallelism: 32
