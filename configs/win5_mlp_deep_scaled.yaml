# Paper Table III: MLP_Deep_Scaled [512, 256, 128, 64] with a W=5 sliding window (input 5*6+3 = 33 for the paper's arm);
# the model's window is linked from data.window. configs/base.yaml holds the rest.
# mpc-clone fit --config configs/win5_mlp_deep_scaled.yaml --data.path data/paper.h5
trainer:
  logger:
    init_args:
      run_name: win5_mlp_deep_scaled
model:
  init_args:
    net:
      class_path: mpc_clone.lightning_modules.MLP
      init_args:
        hidden_dims: [512, 256, 128, 64]
data:
  view: window
  window: 5
