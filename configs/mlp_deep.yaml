# Paper Table III: MLP_Deep [256, 128, 64, 32] on the flat view (configs/base.yaml: MSE loss, AdamW, callback, logger).
# mpc-clone fit --config configs/mlp_deep.yaml --data.path data/paper.h5
trainer:
  logger:
    init_args:
      run_name: mlp_deep
model:
  init_args:
    net:
      class_path: mpc_clone.lightning_modules.MLP
      init_args:
        hidden_dims: [256, 128, 64, 32]
