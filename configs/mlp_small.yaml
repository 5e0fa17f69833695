# Paper Table III: MLP_Small [64, 32] on the flat view, MSE loss.
# mpc-clone fit --config configs/mlp_small.yaml --data.path data/paper.h5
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
    class_path: mpc_clone.workflows.tracking.MpcMLFlowLogger
    init_args:
      experiment_name: paper-architectures
      run_name: mlp_small
model:
  class_path: mpc_clone.lightning_modules.MLPPolicy
  init_args:
    hidden_dims: [64, 32]
    loss: mse
    lr: 0.001
    weight_decay: 0.01
data:
  path: data/paper.h5
  view: flat
  observation: cartesian
  batch_size: 64
  state_noise_std: 0.01
  action_noise_std: 0.005
