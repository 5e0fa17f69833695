# The paper's training recipe (SPEC section 3), layered over a variant:
#   mpc-clone fit --config configs/mlp_deep.yaml --config configs/recipes/paper.yaml --data.path data/paper.h5
# Its Cartesian input [q, qd, p_des], Gaussian noise on the inputs (0.01) and labels (0.005) with
# the label unchanged, a constant learning rate, 50 epochs, the best validation loss.
trainer:
  max_epochs: 50
model:
  init_args:
    lr_scheduler: null
data:
  observation: cartesian
  state_noise_std: 0.01
  action_noise_std: 0.005
checkpoint:
  monitor: val/loss
  mode: min
