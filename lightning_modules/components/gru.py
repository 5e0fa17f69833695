"""Recurrent network: stacked GRU with a linear read-out."""

from __future__ import annotations

from torch import Tensor, nn

from mpc_clone.core.errors import InputError


class GRUNet(nn.Module):
    """Stacked GRU (batch first) followed by a linear layer applied at every time step.

    ``recurrent = True`` tells the policy that this net takes ``(x [B, T, d], h)`` and returns
    ``(y [B, T, n], h)``: it trains on the sequence view and carries ``h`` in closed loop. Every
    constructor argument is kept as an attribute of the same name (see :class:`MLP`).

    Args:
        input_dim: Size of the input vector at each step (the CLI links it from ``data.obs_dim``).
        output_dim: Size of the output vector at each step (the CLI links it from ``data.act_dim``).
        hidden: Hidden-state width of each GRU layer (paper's GRU_Medium: 128).
        layers: Number of stacked GRU layers (paper's GRU_Medium: 2).
        dropout: Dropout between GRU layers (only used when ``layers > 1``).
    """

    recurrent = True

    def __init__(
        self, input_dim: int, output_dim: int, hidden: int = 128, layers: int = 2, dropout: float = 0.0
    ) -> None:
        super().__init__()
        if layers < 1:
            raise InputError(f"GRUNet: layers must be >= 1, got {layers}")
        self.input_dim, self.output_dim = int(input_dim), int(output_dim)
        self.hidden, self.layers, self.dropout = int(hidden), int(layers), float(dropout)
        self.gru = nn.GRU(
            input_size=self.input_dim,
            hidden_size=self.hidden,
            num_layers=self.layers,
            batch_first=True,
            dropout=self.dropout if self.layers > 1 else 0.0,
        )
        self.head = nn.Linear(self.hidden, self.output_dim)

    def forward(self, x: Tensor, h: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Run the GRU over a sequence.

        Args:
            x: Inputs ``[B, T, input_dim]``.
            h: Initial hidden state ``[layers, B, hidden]``; ``None`` means zeros.

        Returns:
            Outputs ``[B, T, output_dim]`` and the final hidden state ``[layers, B, hidden]``.
        """
        if x.dim() != 3:
            raise ValueError(f"GRUNet expects [B, T, d] inputs, got shape {tuple(x.shape)}")
        out, h_n = self.gru(x, h)
        return self.head(out), h_n
