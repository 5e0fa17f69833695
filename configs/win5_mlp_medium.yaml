# Paper Table III: MLP_Medium [128, 64] with a W=5 sliding window (input 5*6+3 = 33), MSE loss.
# mpc-clone fit --config configs/win5_mlp_medium.yaml --data.path data/paper.h5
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
      run_name: win5_mlp_medium
model:
  class_path: mpc_clone.lightning_modules.WindowMLPPolicy
  init_args:
    window: 5
    hidden_dims: [128, 64]
    loss: mse
    lr: 0.001
    weight_decay: 0.01
data:
  path: data/paper.h5
  view: window
  observation: cartesian
  batch_size: 64
  state_noise_std: 0.01
  action_noise_std: 0.005
  window: 5
