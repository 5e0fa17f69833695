"""The MLflow pyfunc model of an exported policy (MLflow's "models from code").

:func:`mpc_clone.model_registry.log_policy_model` logs this file as the model's code, the export
folder as its artifact ``export`` and ``numpy_policy.py`` (the dependency-free runtime of
:mod:`mpc_clone.core.numpy_policy`) in its ``code/`` folder, so that::

    model = mlflow.pyfunc.load_model("models:/NAME/1")
    actions = model.predict(obs)   # float32 [B, d] -> float32 [B, n]

needs MLflow and NumPy only, not mpc-clone, and returns exactly what the NumPy runtime of the export
returns (the same code on the same float32 arrays). ``obs`` is laid out as the manifest's
``input_names`` (the policy's observation mode, raw SI units); the actions are in the units of the
training data's ``actions``, clamped to the training labels' range.

A recurrent policy (GRU) keeps its hidden state between ``predict`` calls, one call per control
step of the same ``B`` episodes; ``params={"reset": True}`` (or a new batch size) starts new
episodes. Feed-forward policies ignore ``reset``.
"""

from __future__ import annotations

import json
from pathlib import Path

import mlflow
import numpy as np
from mlflow.pyfunc import PythonModel

try:  # the logged model: numpy_policy.py is in its code/ folder, which MLflow puts on sys.path
    from numpy_policy import NumpyPolicy
except ImportError:  # this file inside the package
    from mpc_clone.core.numpy_policy import NumpyPolicy


class ExportedPolicyModel(PythonModel):
    """``predict(obs [B, d]) -> actions [B, n]`` with the export's NumPy runtime."""

    def load_context(self, context) -> None:
        folder = Path(context.artifacts["export"])
        self.manifest = json.loads((folder / "manifest.json").read_text())
        self.input_dim = int(self.manifest["input_dim"])
        self.policy = NumpyPolicy(str(folder / "policy.npz"))
        self.policy.reset(1)

    def predict(self, context, model_input: np.ndarray, params: dict | None = None) -> np.ndarray:
        x = np.asarray(model_input, dtype=np.float32)
        if x.ndim == 1:
            x = x[None]
        if x.ndim != 2 or x.shape[1] != self.input_dim:
            raise ValueError(
                f"the policy takes float32 [B, {self.input_dim}] laid out as {self.manifest.get('input_names')};"
                f" got shape {x.shape}"
            )
        if params and params.get("reset"):
            self.policy.reset(len(x))
        return self.policy(x)


mlflow.models.set_model(ExportedPolicyModel())
