# torchvm run configuration. `python train.py` runs the short default experiment.
# Groups: system, scenarios, metric, integrator, tuner; `experiment=<name>` overrides them.
defaults:
  - _self_
  - system: pd_cart
  - scenarios: sine_bank
  - metric: l2
  - integrator: rk4
  - tuner: sampled
  - experiment: pd_cart_quick

name: ???          # set by the experiment
seed: 0            # scenario draws and adversary draws
resume: false      # continue from checkpoint.pt in the run directory if it exists
progress: true     # tqdm progress bar
figures: true      # write PNG figures into the run directory
threads: 1         # torch intra-op threads (small batches run fastest on one)
note: ""           # one line printed at the start of the run (set by experiments)
trust_code: false  # import dotted-path factories named by config files (counts only when typed on the command line)

hydra:
  run:
    dir: outputs/${name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
