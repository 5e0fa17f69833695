# Settings shared by every training config; each variant file (the paper's Table III) adds its
# net, its view and its run name. `mpc-clone fit|validate|test|predict` loads this file first by
# itself, so these are the same:
#   mpc-clone fit --config configs/mlp_deep.yaml --data.path data/paper.h5
#   mpc-clone fit --config configs/base.yaml --config configs/mlp_deep.yaml --data.path data/paper.h5
# Later files and flags override earlier ones.
#
# The recipe here is the one measured best in closed loop (README "Fidelity"): the joint-error
# input [q, qd, q_des - q], no input noise, a cosine learning-rate decay to the end of the fit,
# 15 epochs, the checkpoint chosen by closed-loop final error on the validation seed. The paper's
# recipe (its Cartesian input, noise 0.01/0.005, constant lr, 50 epochs) is one more file:
#   mpc-clone fit --config configs/mlp_deep.yaml --config configs/recipes/paper.yaml ...
seed_everything: 0
trainer:
  max_epochs: 15
  accelerator: cpu
  devices: 1
  log_every_n_steps: 50
  callbacks:
    # closed-loop MuJoCo evaluation: every 5 epochs on the validation seed (50 episodes: model
    # selection), and at the end of fit on the report seed 0 (200 episodes beside the expert)
    - class_path: mpc_clone.callbacks.ClosedLoopEvalCallback
      init_args:
        episodes: 200
        steps: 150
        seed: 0
        protocol: paper
        every_n_epochs: 5
        periodic_episodes: 50
        validation_seed: 1000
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
    lr_scheduler:
      class_path: mpc_clone.lightning_modules.CosineToEnd
data:
  path: data/paper.h5
  view: flat
  observation: joint_error
  batch_size: 64
  state_noise_std: 0.0
  action_noise_std: 0.0
# the checkpoint the final evaluation uses: the best closed-loop final error on the validation seed
checkpoint:
  monitor: val/mean_final_error_m
  mode: min
