# Paper Table III: MLP_Medium [128, 64] on the flat view (configs/base.yaml: MSE loss, AdamW, callback, logger).
# mpc-clone fit --config configs/mlp_medium.yaml --data.path data/paper.h5
trainer:
  logger:
    init_args:
      run_name: mlp_medium
model:
  init_args:
    net:
      class_path: mpc_clone.lightning_modules.MLP
      init_args:
        hidden_dims: [128, 64]
