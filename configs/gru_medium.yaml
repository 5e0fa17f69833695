# Paper Table III: GRU_Medium (hidden 128 x 2 layers) on the sequence view (configs/base.yaml: MSE loss,
# AdamW, callback, logger). Batches are 16 whole episodes (the original took 64: about 1,000
# updates in 50 epochs); the hidden state is carried through each episode, in training and in
# closed loop.
# mpc-clone fit --config configs/gru_medium.yaml --data.path data/paper.h5
trainer:
  logger:
    init_args:
      run_name: gru_medium
model:
  init_args:
    net:
      class_path: mpc_clone.lightning_modules.GRUNet
      init_args:
        hidden: 128
        layers: 2
data:
  view: sequence
  batch_size: 16
