# PPO + history estimator, paper Table IV. Passed to lalo.learning.runner.default_train_cfg and
# then overlaid on its result (algorithm.*, actor.*, critic.*).
num_steps_per_env: 24
num_mini_batches: 4
init_std: 1.0
algorithm:
  value_loss_coef: 1.0       # Table IV
  num_learning_epochs: 5     # Table IV
  clip_param: 0.2            # Table IV
  entropy_coef: 0.003        # Table IV
  gamma: 0.99                # Table IV
  lam: 0.95                  # Table IV (GAE)
  desired_kl: 0.01           # Table IV
  learning_rate: 1.0e-3      # Table IV (adaptive)
  schedule: adaptive
  max_grad_norm: 1.0
  graph_update: false        # ours: the learning phase as static-buffer mini-batch steps replayed as one CUDA graph
                             # (same arithmetic as rsl-rl's PPO.update, tested; CPU: eager). Not yet timed on a GPU.
collapse_guard:              # ours (lalo.learning.collapse_guard): when the mean episode length stays below
  enabled: true              # drop_ratio x its peak over `window` iterations for `patience` iterations, reload the
  drop_ratio: 0.5            # newest checkpoint written before the drop at >= healthy_ratio x the peak, scale the
  patience: 3                # learning rate by lr_factor and go on (rollbacks.jsonl, Train/rollbacks); stop with an
  window: 200                # error after max_rollbacks. Armed once the peak reaches arm_fraction of the max episode
  warmup: 50                 # length, and `warmup` iterations (at least one full episode) after a start/resume/rollback.
  arm_fraction: 0.25
  healthy_ratio: 0.8
  max_rollbacks: 3
  snapshot_interval: 10      # while healthy, keep the runner's state in memory every 10 iterations (the newest
  snapshots: 3               # `snapshots`) to roll back to: checkpoints every save_interval come too rarely
  onset_margin: 5            # return to a state kept >= 5 iterations before the drop (the lengths lag the policy)
  lr_factor: 0.5
  max_loss: 1.0e+10          # always on: a non-finite loss or one above this stops training (the last checkpoint stays)
actor:
  hidden_dims: [512, 256, 256]   # Table IV
  activation: elu
  raw_prescaled_fields: true     # ours: the estimator's unit-norm latent skips the input normalizer (its std is ~0.07,
                                 # which amplified a shift of it ~15x); checkpoints record it (actor_raw_columns)
critic:
  hidden_dims: [512, 256, 256]
  activation: elu
  raw_prescaled_fields: true   # ours: the Table III parameters and rho (already in [-1, 1]) skip the input normalizer,
                               # whose running std of a column at curriculum level 0 is ~0 (lalo.learning.normalization)
estimator:                   # Table IV: source/target encoders [256, 256], history 6, latent 32
  history_length: 6
  encoder_hidden_dims: [256, 256]
  target_hidden_dims: [256, 256]
  latent_dim: 32
  num_prototypes: 64
  temperature: 3.0
  sinkhorn_eps: 0.05
  sinkhorn_iters: 3
  learning_rate: 1.0e-3
  max_grad_norm: 10.0
  raw_prescaled_fields: true   # ours: the same for the target encoder's normalizer over the successor frame
  policy_tau: 0.1              # ours: the policy reads (and export ships) a slow copy of the source encoder, moved 0.1
                               # of the way to the trained one per update (1.0: the trained one, as in the paper)
