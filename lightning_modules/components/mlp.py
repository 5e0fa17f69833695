"""Fully connected network."""

from __future__ import annotations

from torch import Tensor, nn

from mpc_clone.core.errors import InputError

_ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    "gelu": nn.GELU,
    "elu": nn.ELU,
    "silu": nn.SiLU,
    "leaky_relu": nn.LeakyReLU,
}


class MLP(nn.Module):
    """Multi-layer perceptron: ``Linear -> activation -> dropout`` per hidden layer, linear output.

    Every constructor argument is kept as an attribute of the same name, so the policy can record
    the net as ``class_path``/``init_args`` in its hyperparameters (a checkpoint rebuilds it).

    Args:
        input_dim: Size of the input vector (the CLI links it from ``data.obs_dim``).
        output_dim: Size of the output vector (the CLI links it from ``data.act_dim``).
        hidden_dims: Widths of the hidden layers, input side first. Empty gives a linear model.
            The default is the paper's MLP_Deep.
        activation: One of ``relu``, ``tanh``, ``gelu``, ``elu``, ``silu``, ``leaky_relu``.
        dropout: Dropout probability after each hidden activation (0 disables it).
    """

    recurrent = False

    def __init__(
        self,
        input_dim: int,
        output_dim: int,
        hidden_dims: list[int] = [256, 128, 64, 32],  # noqa: B006 (copied below; the CLI shows the default)
        activation: str = "relu",
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise InputError(f"MLP: unknown activation {activation!r}; choose from {sorted(_ACTIVATIONS)}")
        if not 0.0 <= dropout < 1.0:
            raise InputError(f"MLP: dropout must be in [0, 1), got {dropout}")
        self.input_dim, self.output_dim = int(input_dim), int(output_dim)
        self.hidden_dims = [int(h) for h in hidden_dims]
        self.activation, self.dropout = activation, float(dropout)
        layers: list[nn.Module] = []
        width = self.input_dim
        for hidden in self.hidden_dims:
            layers.append(nn.Linear(width, hidden))
            layers.append(_ACTIVATIONS[activation]())
            if dropout > 0.0:
                layers.append(nn.Dropout(dropout))
            width = hidden
        layers.append(nn.Linear(width, self.output_dim))
        self.layers = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        """Map ``x [..., input_dim]`` to ``[..., output_dim]``."""
        return self.layers(x)
