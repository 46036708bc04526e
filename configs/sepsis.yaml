# FedSkill on the sepsis cohort simulated from the icu-sepsis MDP (docs/sepsis.md):
#   fedskill-secure train --config configs/sepsis.yaml
# Model and loss values are the paper's Table 2 sepsis row; segment length and batch size
# are its section 4.1.1 and 4.2 values. Trains on survivors and deceased, evaluates on the
# survivors. Needs the MDP's arrays: pip install --no-deps -r requirements/sepsis.txt
# Keys not given keep the built-in defaults (configs/gridworld.yaml shows them all).
seed: 0
data:
  source: sepsis
  seed: 0
  segment_length: 4      # m
  sepsis:
    n_trajectories: 11419  # the paper's Table 1
    actions: iv          # iv: the paper's 5 IV-fluid levels | joint: 25 fluid x vasopressor levels
    max_steps: 20        # actions recorded per stay (the source's 20 four-hour steps)
model:
  prototypes: 30         # k
  dim: 64                # h
  hidden: 128
  activation: relu
  hard_selection: false
  gumbel_tau: 1.0
loss:
  l1: 0.20               # lambda_1, clustering L_c
  l2: 0.15               # lambda_2, evidence L_e
  l3: 0.05               # lambda_3, diversity L_d
  d_min: 1.0
  reduction: mean
federation:
  clients: 3
  rounds: 20             # chosen on the validation split (docs/sepsis.md)
  local_epochs: 3
  batch_size: 64
  lr: 0.01
  algorithm: fedavg
  mu: 0.01
  prototype_aggregation: cluster
  clustering: kmeans
  clusters: 30           # K = k, as the paper adopts
  clustering_max_iter: 100
  alignment: loop        # loop | single (one aggregation instance per round)
  dropout_rate: 0.0
