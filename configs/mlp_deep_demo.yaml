# The demo's recipe on MLP_Deep (what `mpc-clone demo` fits; configs/base.yaml underneath): batch
# 512 with lr 0.003, 15 epochs, the last epoch's weights (no periodic evaluation to select on).
# One file, so that `mpc-clone dagger --config` (one training config) and the study take it too:
#   mpc-clone fit --config configs/mlp_deep_demo.yaml --data.path data/demo.h5 --data.observation joint_error_observer
trainer:
  callbacks:
    - class_path: mpc_clone.callbacks.ClosedLoopEvalCallback
      init_args:
        episodes: 200
        steps: 150
        seed: 0
        protocol: paper
        every_n_epochs: null
        validation_seed: 1000
        workers: 2
  logger:
    init_args:
      run_name: mlp_deep_demo
model:
  init_args:
    net:
      class_path: mpc_clone.lightning_modules.MLP
      init_args:
        hidden_dims: [256, 128, 64, 32]
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 0.003
        weight_decay: 0.01
data:
  batch_size: 512
checkpoint:
  monitor: null
