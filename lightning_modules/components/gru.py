"""Recurrent network: stacked GRU with a linear read-out."""

from __future__ import annotations

from torch import Tensor, nn


class GRUNet(nn.Module):
    """Stacked GRU (batch first) followed by a linear layer applied at every time step.

    Args:
        input_dim: Size of the input vector at each step.
        output_dim: Size of the output vector at each step.
        hidden: Hidden-state width of each GRU layer.
        layers: Number of stacked GRU layers.
        dropout: Dropout between GRU layers (only used when ``layers > 1``).
    """

    def __init__(self, input_dim: int, output_dim: int, hidden: int, layers: int, dropout: float = 0.0) -> None:
        super().__init__()
        if layers < 1:
            raise ValueError(f"layers must be >= 1, got {layers}")
        self.gru = nn.GRU(
            input_size=input_dim,
            hidden_size=hidden,
            num_layers=layers,
            batch_first=True,
            dropout=dropout if layers > 1 else 0.0,
        )
        self.head = nn.Linear(hidden, output_dim)
        self.input_dim = input_dim
        self.output_dim = output_dim
        self.hidden = hidden
        self.layers = layers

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
