# Settings shared by every training config; each variant file (the paper's Table III) adds its
# net, its view and its run name. `mpc-clone fit|validate|test|predict` loads this file first by
# itself, so these are the same:
#   mpc-clone fit --config configs/mlp_deep.yaml --data.path data/paper.h5
#   mpc-clone fit --config configs/base.yaml --config configs/mlp_deep.yaml --data.path data/paper.h5
# Later files and flags override earlier ones.
seed_everything: 0
trainer:
  max_epochs: 50
  accelerator: cpu
  devices: 1
  log_every_n_steps: 50
  callbacks:
    # closed-loop MuJoCo success at the end of fit (200 episodes beside the expert) and every 10 epochs
    - class_path: mpc_clone.callbacks.ClosedLoopEvalCallback
      init_args:
        episodes: 200
        steps: 150
        seed: 0
        protocol: paper
        every_n_epochs: 10
        periodic_episodes: 20
        workers: 2
  logger:
    class_path: mpc_clone.callbacks.MpcMLFlowLogger
    init_args:
      experiment_name: paper-architectures
model:
  class_path: mpc_clone.lightning_modules.BCPolicy
  init_args:
    # net: set by each variant; its input_dim/output_dim come from the data (data.obs_dim, data.act_dim)
    loss: mse
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 0.001
        weight_decay: 0.01
    lr_scheduler: null
data:
  path: data/paper.h5
  view: flat
  observation: cartesian
  batch_size: 64
  state_noise_std: 0.01
  action_noise_std: 0.005
