# Default configuration: FedSkill on the embedded four-rooms grid-world.
# Model and loss values are the paper's Table 2 grid-world row.
seed: 0
data:
  source: gridworld      # gridworld | sepsis (configs/sepsis.yaml)
  n_trajectories: 14195
  seed: 0
  exploration: 0.05      # expert takes a uniformly random action with this probability
  segment_length: 8      # m
model:
  prototypes: 20         # k
  dim: 4                 # h
  hidden: 128
  activation: relu       # the policy's nonlinearity: relu | tanh
  hard_selection: false  # true: Gumbel-Softmax hard skill selection
  gumbel_tau: 1.0
  rollouts: 64           # gail, acil: episodes the policy plays per local step
  discount: 0.9          # gail, acil: gamma of the policy gradient's reward-to-go
  policy_lr: 0.001       # gail, acil: the policy's Adam step (the discriminators': federation.lr)
loss:
  l1: 0.25
  l2: 0.25
  l3: 0.15
  d_min: 1.0
  reduction: mean       # sum: the paper's formulas verbatim; mean: each term over its count
federation:
  clients: 3
  rounds: 40
  local_epochs: 3
  batch_size: 256
  lr: 0.01
  algorithm: fedavg      # fedavg | fedprox
  mu: 0.01
  prototype_aggregation: cluster   # cluster (FedSkill) | average (FedSkill_Avg / FedSkill_Prox)
  clustering: kmeans     # kmeans | gmm
  clusters: 20           # K
  match: one_to_one      # one_to_one (keeps prototypes distinct) | nearest (the paper's rule)
  clustering_max_iter: 100   # read with alignment loop
  alignment: loop        # loop (weights, then clustering to convergence) | single (one instance per round)
  dropout_rate: 0.0      # simulation: chance a client vanishes in a round
secagg:
  enabled: true          # false = the plaintext reference path (--no-secagg)
  threshold: 0.6666666666666666   # fraction of an instance's clients needed to unmask
  graph: complete        # complete | sparse (SecAgg+)
  degree: null           # sparse graph degree; null = about 3 log2 n
  clip: 1000000.0        # fixed-point range of every uploaded coordinate
  bits: 64               # ring modulus 2^bits
dp:
  epsilon: null          # each client's target for the whole run; null = no DP (--epsilon)
  delta: null            # null = 1 / (10 public_units), rounded down to one significant digit
  max_grad_norm: 1.0     # clipping norm of one unit's gradient
  privacy_unit: trajectory   # trajectory | segment (weaker)
  public_units: null     # each site's size, declared public; null = from the config (2900 here)
  expected_batch_units: 256.0  # Poisson rate = this / public_units
  lr: 0.03               # Adam step under DP-SGD; null = federation.lr
  hidden: 64             # policy width under DP-SGD; null = model.hidden
  activation: tanh       # policy nonlinearity under DP-SGD; null = model.activation
  evidence_weight: 0.5   # l2 of the per-unit L_e under DP-SGD; null = loss.l2
  accountant: prv        # prv | rdp
