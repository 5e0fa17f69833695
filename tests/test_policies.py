"""BCPolicy: normalisation inside the module, views from the injected net, masked sequence loss, GRU
stepping, optimiser/scheduler factories, plain hparams and checkpoints without the CLI, a tiny real fit."""

from __future__ import annotations

import functools

import lightning.pytorch as L
import pytest
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset

from mpc_clone.core.errors import MpcCloneError
from mpc_clone.core.observation import OBS_MODES
from mpc_clone.lightning_modules import MLP, BCPolicy, GRUNet
from mpc_clone.lightning_modules.checkpoint_io import CheckpointError, load_module
from mpc_clone.lightning_modules.injected import describe
from mpc_clone.lightning_modules.module_policy import ModulePolicy
from mpc_clone.lightning_modules.normalizer import Normalizer

D, N = 5, 3


def mlp_policy(hidden_dims=(8,), d: int = D, n: int = N, **kw) -> BCPolicy:
    return BCPolicy(MLP(d, n, list(hidden_dims)), **kw)


def _stats(d: int = D, n: int = N, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "obs_mean": torch.randn(d, generator=g),
        "obs_std": torch.rand(d, generator=g) + 0.5,
        "act_mean": torch.randn(n, generator=g),
        "act_std": torch.rand(n, generator=g) * 3 + 0.5,
    }


# ------------------------------------------------------------------ components / normalizer
def test_mlp_shapes_and_layers():
    net = MLP(4, 2, [8, 6], activation="tanh", dropout=0.1)
    assert net(torch.randn(7, 4)).shape == (7, 2)
    linears = [m for m in net.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(4, 8), (8, 6), (6, 2)]
    with pytest.raises(ValueError, match="activation"):
        MLP(4, 2, [8], activation="nope")


def test_gru_net_shapes():
    net = GRUNet(4, 2, hidden=8, layers=2)
    y, h = net(torch.randn(3, 6, 4))
    assert y.shape == (3, 6, 2) and h.shape == (2, 3, 8)


def test_normalizer_round_trip_and_std_clamp():
    norm = Normalizer(3)
    x = torch.randn(10, 3, dtype=torch.float32)
    torch.testing.assert_close(norm.normalize(x), x)  # identity by default
    norm.set_stats(torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64), torch.tensor([2.0, 0.0, 0.1]))
    assert norm.mean.dtype == torch.float32
    assert norm.std[1].item() == pytest.approx(1e-3)
    torch.testing.assert_close(norm.normalize(x)[:, 0], (x[:, 0] - 1.0) / 2.0)
    torch.testing.assert_close(norm.denormalize(norm.normalize(x)), x, atol=1e-5, rtol=1e-5)
    assert set(norm.state_dict()) == {"mean", "std"}
    with pytest.raises(ValueError, match="dim 3"):
        norm.set_stats(torch.zeros(4), torch.ones(4))


# ------------------------------------------------------------------ normalisation inside the policy
def test_forward_takes_raw_obs_and_returns_raw_actions():
    torch.manual_seed(0)
    model = mlp_policy([16, 8]).eval()
    s = _stats()
    model.set_normalization(**s)
    obs = torch.randn(4, D) * 3 + 1
    manual = model.net((obs - s["obs_mean"]) / s["obs_std"]) * s["act_std"] + s["act_mean"]
    torch.testing.assert_close(model(obs), manual)
    torch.testing.assert_close(model.predict_step({"obs": obs}, 0), manual)
    torch.testing.assert_close(model.step(obs), manual)
    assert bool(model.stats_set)


def test_stats_survive_state_dict_and_are_not_overwritten_by_setup(tmp_path):
    torch.manual_seed(0)
    s = _stats(seed=1)
    src = mlp_policy([8])
    src.set_normalization(**s)
    state = src.state_dict()
    assert {"obs_norm.mean", "obs_norm.std", "act_norm.mean", "act_norm.std", "stats_set"} <= set(state)

    dst = mlp_policy([8])
    assert not bool(dst.stats_set)
    dst.load_state_dict(state)
    obs = torch.randn(6, D)
    torch.testing.assert_close(dst(obs), src(obs))

    other = _stats(seed=2)
    dm = _SeqOrFlatDataModule(flat_batch(), stats=other)
    trainer = L.Trainer(logger=False, enable_progress_bar=False, enable_model_summary=False)
    trainer.validate(dst, datamodule=dm, verbose=False)
    torch.testing.assert_close(dst.obs_norm.mean, s["obs_mean"])  # setup kept the loaded stats
    torch.testing.assert_close(dst.act_norm.std, s["act_std"])

    fresh = mlp_policy([8])
    trainer.validate(fresh, datamodule=dm, verbose=False)
    torch.testing.assert_close(fresh.obs_norm.mean, other["obs_mean"])  # a fresh model takes them
    assert bool(fresh.stats_set)


def _fit_and_save(model: BCPolicy, path, data: dict | None = None, stats: dict | None = None) -> None:
    trainer = L.Trainer(
        max_epochs=1, logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False
    )
    trainer.fit(model, datamodule=_SeqOrFlatDataModule(data or flat_batch(), stats=stats or _stats(seed=3)))
    trainer.save_checkpoint(path)


def test_a_module_built_in_python_saves_plain_hparams_and_loads_back(tmp_path):
    """No CLI: the net and the optimiser are recorded as class_path/init_args, and load_module rebuilds
    the same policy from them (``load_from_checkpoint`` needs the CLI's instantiator record, or net=)."""
    torch.manual_seed(0)
    sgd = functools.partial(torch.optim.SGD, lr=0.05, momentum=0.9)
    model = BCPolicy(MLP(D, N, [8], activation="tanh"), optimizer=sgd, input_window=4, observation="joint_target")
    path = tmp_path / "m.ckpt"
    _fit_and_save(model, path)
    hp = torch.load(path, weights_only=True)["hyper_parameters"]  # plain types only: weights_only works
    assert hp["net"] == {
        "class_path": "mpc_clone.lightning_modules.components.mlp.MLP",
        "init_args": {"input_dim": D, "output_dim": N, "hidden_dims": [8], "activation": "tanh", "dropout": 0.0},
    }
    assert hp["optimizer"]["class_path"] == "torch.optim.sgd.SGD"
    assert hp["optimizer"]["init_args"]["momentum"] == 0.9 and hp["optimizer"]["init_args"]["weight_decay"] == 0
    assert hp["input_window"] == 4 and hp["observation"] == "joint_target" and hp["lr_scheduler"] is None

    obs = torch.randn(3, D)
    for loaded in (load_module(path), load_module(str(path))):
        assert (loaded.window, loaded.view, loaded.input_dim) == (4, "window", D)
        assert loaded.hparams.observation == "joint_target" and loaded.net.activation == "tanh"
        torch.testing.assert_close(loaded.act_norm.mean, _stats(seed=3)["act_mean"])
        torch.testing.assert_close(loaded.eval()(obs), model.eval()(obs))
        optimizer = loaded.configure_optimizers()  # the recorded optimiser, not the default AdamW
        assert type(optimizer) is torch.optim.SGD and optimizer.defaults["lr"] == 0.05
        assert optimizer.defaults["weight_decay"] == 0


def test_a_gru_checkpoint_loads_back_with_its_hidden_state_api(tmp_path):
    torch.manual_seed(0)
    model = BCPolicy(GRUNet(D, N, hidden=8, layers=2))
    path = tmp_path / "gru.ckpt"
    _fit_and_save(model, path, data=seq_batch())
    loaded = load_module(path).eval()
    assert loaded.recurrent and loaded.view == "sequence" and loaded.net.gru.num_layers == 2
    policy = ModulePolicy(loaded)
    assert (policy.window, policy.input_dim, policy.observation, policy.name) == (1, D, "cartesian", "GRUNet")
    obs = seq_batch()["obs"]
    policy.reset(obs.shape[0])
    stepped = [policy(obs[:, t].numpy()) for t in range(3)]
    expected = model.eval()(obs[:, :3]).detach().numpy()
    for t in range(3):
        assert stepped[t] == pytest.approx(expected[:, t], abs=1e-5)


def test_load_module_refuses_a_net_it_cannot_rebuild(tmp_path):
    class Opaque(torch.nn.Module):  # keeps no attribute for its constructor argument
        def __init__(self, width: int) -> None:
            super().__init__()
            self.input_dim, self.output_dim = D, N
            self.lin = torch.nn.Linear(D, N)

        def forward(self, x):
            return self.lin(x)

    with pytest.warns(UserWarning, match="cannot rebuild its net"):
        model = BCPolicy(Opaque(4))
    path = tmp_path / "opaque.ckpt"
    _fit_and_save(model, path)
    with pytest.raises(CheckpointError, match="no rebuildable net"):
        load_module(path)
    with pytest.raises(CheckpointError, match="checkpoint not found"):
        load_module(tmp_path / "none.ckpt")
    # a truncated file: one project error (the CLI's one boundary type) that names the file
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(path.read_bytes()[:3000])
    with pytest.raises(CheckpointError, match=f"{truncated} is not a readable checkpoint") as err:
        load_module(truncated)
    assert isinstance(err.value, MpcCloneError) and "\n" not in str(err.value)


def test_describe_records_classes_partials_and_nets():
    assert describe(None) is None
    adamw = describe(torch.optim.AdamW)
    assert adamw["class_path"] == "torch.optim.adamw.AdamW" and adamw["init_args"]["weight_decay"] == 0.01
    assert adamw["init_args"]["betas"] == [0.9, 0.999]  # tuples become lists (plain YAML)
    step = describe(functools.partial(torch.optim.lr_scheduler.StepLR, step_size=3))
    assert step["init_args"]["step_size"] == 3 and step["init_args"]["gamma"] == 0.1
    assert describe(GRUNet(4, 2, hidden=8, layers=3))["init_args"] == {
        "input_dim": 4, "output_dim": 2, "hidden": 8, "layers": 3, "dropout": 0.0,
    }  # fmt: skip
    assert isinstance(describe(lambda p: torch.optim.SGD(p, lr=1.0)), str)  # readable, not rebuildable


# ------------------------------------------------------------------ losses
def flat_batch(b: int = 32, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"obs": torch.randn(b, D, generator=g), "act": torch.randn(b, N, generator=g) * 2}


def test_loss_selection_mae_vs_mse_in_normalised_space():
    batch = flat_batch()
    s = _stats()
    losses = {}
    for name in ("mse", "mae"):
        torch.manual_seed(0)
        model = mlp_policy([8], loss=name)
        model.set_normalization(**s)
        loss, preds, targets = model.model_step(batch)
        pred_n = (preds - s["act_mean"]) / s["act_std"]
        target_n = (batch["act"] - s["act_mean"]) / s["act_std"]
        ref = F.mse_loss if name == "mse" else F.l1_loss
        torch.testing.assert_close(loss, ref(pred_n, target_n), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(targets, batch["act"])  # targets in raw units
        assert loss.requires_grad and not preds.requires_grad
        losses[name] = loss.item()
    assert losses["mse"] != pytest.approx(losses["mae"])
    with pytest.raises(ValueError, match="loss"):
        mlp_policy(loss="huber")


# ------------------------------------------------------------------ sequences / GRU
def seq_batch(lengths=(7, 4, 2), seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    b, t = len(lengths), max(lengths)
    mask = torch.arange(t)[None, :] < torch.tensor(lengths)[:, None]
    return {"obs": torch.randn(b, t, D, generator=g), "act": torch.randn(b, t, N, generator=g), "mask": mask}


def _gru() -> BCPolicy:
    torch.manual_seed(0)
    model = BCPolicy(GRUNet(D, N, hidden=16, layers=2)).eval()
    model.set_normalization(**_stats())
    return model


def test_masked_sequence_loss_ignores_padded_steps():
    model = _gru()
    batch = seq_batch()
    loss, preds, targets = model.model_step(batch)
    assert preds.shape == targets.shape == (int(batch["mask"].sum()), N)
    model.val_metrics.update(preds, targets)
    metrics = model.val_metrics.compute()
    model.val_metrics.reset()

    garbage = {k: v.clone() for k, v in batch.items()}
    pad = ~batch["mask"]
    garbage["obs"][pad] = 1e3
    garbage["act"][pad] = -1e3
    loss2, preds2, targets2 = model.model_step(garbage)
    torch.testing.assert_close(loss2, loss)
    torch.testing.assert_close(preds2, preds)
    model.val_metrics.update(preds2, targets2)
    for k, v in model.val_metrics.compute().items():
        torch.testing.assert_close(v, metrics[k])

    # the masked loss equals the loss over the unpadded episodes run one by one
    lengths = batch["mask"].sum(1).tolist()
    per_ep = [
        model.model_step({"obs": batch["obs"][i : i + 1, :L_], "act": batch["act"][i : i + 1, :L_]})[1]
        for i, L_ in enumerate(lengths)
    ]
    torch.testing.assert_close(torch.cat(per_ep), preds, atol=1e-5, rtol=1e-5)


def test_masked_out_steps_inside_a_sequence_do_not_count():
    """Flagged expert steps in the middle of an episode are masked out like padding."""
    batch = seq_batch()
    batch["mask"][0, 2] = False
    model = _gru()
    loss, preds, _ = model.model_step(batch)
    changed = {k: v.clone() for k, v in batch.items()}
    changed["act"][0, 2] += 100.0  # the label of the masked step
    loss2, preds2, _ = model.model_step(changed)
    torch.testing.assert_close(loss, loss2)
    assert preds.shape[0] == int(batch["mask"].sum())


def test_gru_step_matches_sequence_forward():
    model = _gru()
    obs = seq_batch()["obs"] * 2 + 1
    full = model(obs)
    model.reset_state(batch_size=obs.shape[0])
    stepped = torch.stack([model.step(obs[:, t]) for t in range(obs.shape[1])], dim=1)
    torch.testing.assert_close(stepped, full, atol=1e-5, rtol=1e-5)

    # memory is carried: without a reset the second pass starts from the old hidden state
    not_reset = model.step(obs[:, 0])
    assert not torch.allclose(not_reset, full[:, 0], atol=1e-4)
    model.reset_state(obs.shape[0])
    torch.testing.assert_close(model.step(obs[:, 0]), full[:, 0], atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="reset_state"):
        model.step(obs[:1, 0])
    with pytest.raises(ValueError, match="sequences"):
        model(obs[:, 0])


# ------------------------------------------------------------------ a real tiny fit
class _TensorDictDataset(Dataset):
    def __init__(self, tensors: dict[str, torch.Tensor]) -> None:
        self.tensors = tensors

    def __len__(self) -> int:
        return len(next(iter(self.tensors.values())))

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[i] for k, v in self.tensors.items()}


class _SeqOrFlatDataModule(L.LightningDataModule):
    def __init__(self, train: dict, val: dict | None = None, stats: dict | None = None, bs: int = 16) -> None:
        super().__init__()
        self.train, self.val, self.stats, self.bs = train, val or train, stats, bs

    def normalization_stats(self) -> dict[str, torch.Tensor] | None:
        return self.stats

    def train_dataloader(self):
        return DataLoader(_TensorDictDataset(self.train), batch_size=self.bs, shuffle=True)

    def val_dataloader(self):
        return DataLoader(_TensorDictDataset(self.val), batch_size=self.bs)


def _linear_data(b: int, w: torch.Tensor, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(b, D, generator=g) * torch.tensor([1.0, 5.0, 0.2, 2.0, 1.0]) + 3.0
    return {"obs": obs, "act": obs @ w.T}


def test_tiny_fit_learns_linear_map_and_logs_metrics():
    torch.manual_seed(0)
    w = torch.randn(N, D)
    train, val = _linear_data(256, w, 1), _linear_data(64, w, 2)
    stats = {
        "obs_mean": train["obs"].mean(0),
        "obs_std": train["obs"].std(0),
        "act_mean": train["act"].mean(0),
        "act_std": train["act"].std(0),
    }
    adam = functools.partial(torch.optim.AdamW, lr=1e-2, weight_decay=0.0)
    model = mlp_policy([32], optimizer=adam)
    dm = _SeqOrFlatDataModule(train, val, stats)
    with torch.no_grad():
        model.set_normalization(**stats)
        before = model.model_step(val)[0].item()
        model.stats_set.fill_(False)  # let setup() copy them from the datamodule
        model.obs_norm.set_stats(torch.zeros(D), torch.ones(D))

    trainer = L.Trainer(
        max_epochs=2,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    trainer.fit(model, datamodule=dm)
    torch.testing.assert_close(model.obs_norm.mean, stats["obs_mean"])
    model.eval()
    with torch.no_grad():
        after = model.model_step(val)[0].item()
        preds = model(val["obs"])
    assert after < 0.5 * before

    logged = trainer.callback_metrics
    assert {
        "train/loss",
        "val/loss",
        "val/mse",
        "val/rmse",
        "val/direction_accuracy",
        "val/ev_joint2",
        "train/mse_joint0",
    } <= set(logged)
    # val/mse is the last epoch only (the collection was reset), in raw units
    assert logged["val/mse"].item() == pytest.approx(F.mse_loss(preds, val["act"]).item(), rel=1e-4)
    assert logged["val/loss"].item() == pytest.approx(after, rel=1e-4)


def _short_fit(model: BCPolicy, epochs: int = 2) -> L.Trainer:
    trainer = L.Trainer(
        max_epochs=epochs,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_train_batches=1,
        limit_val_batches=0,
    )
    trainer.fit(model, datamodule=_SeqOrFlatDataModule(flat_batch(), stats=_stats()))
    return trainer


def test_optimizer_and_scheduler_come_from_the_injected_factories():
    torch.manual_seed(0)
    trainer = _short_fit(mlp_policy([4]))
    (default,) = trainer.optimizers
    assert type(default) is torch.optim.AdamW and default.defaults["lr"] == 1e-3  # the default: AdamW(lr=1e-3)
    assert default.defaults["weight_decay"] == 0.01 and not trainer.lr_scheduler_configs

    cosine = functools.partial(torch.optim.lr_scheduler.CosineAnnealingLR, T_max=2)
    sgd = functools.partial(torch.optim.SGD, lr=1e-2)
    trainer = _short_fit(mlp_policy([4], optimizer=sgd, lr_scheduler=cosine))
    (optimizer,) = trainer.optimizers
    assert type(optimizer) is torch.optim.SGD
    assert optimizer.param_groups[0]["lr"] == pytest.approx(0.0, abs=1e-9)  # annealed over the 2 epochs
    assert trainer.lr_scheduler_configs[0].interval == "epoch"

    step = functools.partial(torch.optim.lr_scheduler.StepLR, step_size=1, gamma=0.5)
    trainer = _short_fit(mlp_policy([4], optimizer=sgd, lr_scheduler=step, lr_interval="step"), epochs=1)
    assert trainer.lr_scheduler_configs[0].interval == "step"
    plateau = functools.partial(torch.optim.lr_scheduler.ReduceLROnPlateau, patience=0)
    config = mlp_policy([4], lr_scheduler=plateau).configure_optimizers()["lr_scheduler"]
    assert config["monitor"] == "val/loss"


def test_the_view_follows_from_the_net_and_the_input_window():
    flat, window, gru = mlp_policy(), mlp_policy(input_window=5, d=33), BCPolicy(GRUNet(D, N, hidden=8, layers=1))
    assert (flat.view, flat.window, flat.recurrent) == ("flat", 1, False)
    assert (window.view, window.window, window.input_dim) == ("window", 5, 33)
    assert (gru.view, gru.window, gru.recurrent) == ("sequence", 1, True)
    assert (flat.arch, gru.arch) == ("MLP", "GRUNet")
    with pytest.raises(ValueError, match="recurrent net takes the sequence view"):
        BCPolicy(GRUNet(D, N, hidden=8, layers=1), input_window=5)
    with pytest.raises(TypeError, match="input_dim and output_dim"):
        BCPolicy(torch.nn.Linear(D, N))


def test_hparams_and_defaults_for_cli():
    assert MLP(D, N).hidden_dims == [256, 128, 64, 32]  # the paper's MLP_Deep
    gru = GRUNet(D, N)
    assert gru.gru.num_layers == 2 and gru.gru.hidden_size == 128  # the paper's GRU_Medium
    model = mlp_policy()
    assert model.hparams.observation == "cartesian" and model.hparams.loss == "mse"
    assert model.hparams.input_window == 1 and model.hparams.lr_scheduler is None
    for mode in OBS_MODES:  # every mode of the core, none copied here
        assert mlp_policy(observation=mode).hparams.observation == mode
    with pytest.raises(ValueError, match="observation"):
        mlp_policy(observation="pixels")
    with pytest.raises(ValueError, match="input_window"):
        mlp_policy(input_window=0)


@pytest.mark.filterwarnings("ignore:You defined a `validation_step` but have no `val_dataloader`")
@pytest.mark.filterwarnings("ignore:BCPolicy. no normalization statistics")  # a bare loader, on purpose
def test_cosine_to_end_follows_the_trainers_length():
    import lightning.pytorch as L

    from mpc_clone.lightning_modules import MLP, CosineToEnd

    model = BCPolicy(MLP(4, 2, [8]), lr_scheduler=lambda opt: CosineToEnd(opt, floor=0.1))
    x = torch.randn(64, 4)
    data = DataLoader([{"obs": x[i], "act": x[i, :2]} for i in range(64)], batch_size=16)
    lrs = []

    class Record(L.Callback):
        def on_train_epoch_start(self, trainer, pl_module):
            lrs.append(trainer.optimizers[0].param_groups[0]["lr"])

    trainer = L.Trainer(max_epochs=5, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, callbacks=[Record()], accelerator="cpu")  # fmt: skip
    trainer.fit(model, data)
    import math

    import numpy as np

    expected = [1e-3 * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * t / 5))) for t in range(5)]
    np.testing.assert_allclose(lrs, expected, rtol=1e-9)
    assert trainer.lr_scheduler_configs[0].scheduler.length == 5


@pytest.mark.parametrize("observation", ["joint_error", "joint_error_observer"])
def test_a_goal_anchored_policy_commands_the_experts_rest_on_the_goal_in_training_and_every_runtime(
    tmp_path, observation
):
    """goal_anchor: u = f(q, qd, e) - f(q, 0, 0) (0 at rest on the goal), and in the observer mode
    u = f(q, qd, e, d) - f(q, 0, 0, d) - d (the offset-free expert's rest -d_hat), for any weights
    and statistics, in the loss the fit optimises (model_step), in step, and in the NumPy, ONNX
    and TorchScript exports; refused where rest on the goal is not known (another observation, a
    GRU, a window)."""
    import json

    import numpy as np

    from mpc_clone.core.exported import load_exported
    from mpc_clone.export_writers import write_formats
    from mpc_clone.workflows.export import module_arrays

    torch.manual_seed(0)
    observer = observation == "joint_error_observer"
    d = (4 if observer else 3) * N
    extra = {"observer": {"gain": 0.2, "delay": 1, "dt": 0.05}} if observer else {}
    model = mlp_policy((16, 16), d=d, observation=observation, goal_anchor=True, **extra)
    stats = _stats(d, N)
    model.set_normalization(**stats)
    x = torch.randn(6, d)
    rest = x.clone()
    rest[:, N : 3 * N] = 0.0  # any posture (and disturbance estimate), at rest on its goal
    expected = -rest[:, 3 * N :] if observer else torch.zeros(6, N)
    assert (model.step(rest) - expected).abs().max() < 1e-5 and (model.step(x) - expected).abs().min() > 0
    plain = mlp_policy((16, 16), d=d, observation=observation, **extra)
    plain.load_state_dict(model.state_dict())
    plain.set_normalization(**stats)
    assert torch.allclose(model(x), plain(x) - plain(rest) + expected, atol=1e-5)  # one net, two passes
    loss, preds, _ = model.model_step({"obs": x, "act": torch.randn(6, N)})
    assert torch.isfinite(loss) and torch.allclose(preds, model(x), atol=1e-5)
    arrays = module_arrays(model)
    assert ("anchor_rest" in arrays) is observer  # a file with the joint_error anchor is as it was
    write_formats(arrays, tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps(
        {"observation": observation, "window": 1, "input_dim": d, "output_dim": N, "kind": "mlp",
         **({"observer": extra["observer"]} if observer else {})}
    ))  # fmt: skip
    for fmt in ("numpy", "onnx", "torchscript"):
        policy = load_exported(tmp_path, fmt)
        policy.reset(6)
        np.testing.assert_allclose(policy(x.numpy()), model.step(x).numpy(), atol=1e-5)
        np.testing.assert_allclose(policy(rest.numpy()), expected.numpy(), atol=1e-5)
    if observer:
        return
    with pytest.raises(MpcCloneError, match="needs a flat joint_error or joint_error_observer policy, not 'cartesian'"):
        mlp_policy(observation="cartesian", goal_anchor=True)
    with pytest.raises(MpcCloneError, match="goal_anchor.*window 5"):
        mlp_policy(d=5 * 2 * N + N, observation="joint_error", input_window=5, goal_anchor=True)
    with pytest.raises(MpcCloneError, match="goal_anchor.*recurrent"):
        BCPolicy(GRUNet(d, N), observation="joint_error", goal_anchor=True)


def test_the_default_goal_anchor_is_decided_from_the_data_and_kept():
    """goal_anchor None: unanchored until data is attached; then anchored for a flat joint_error
    policy whose data's expert rests at 0 (the linear MPC, the NMPC without joint springs; not the
    offset-free one)
    and for a flat observer-input policy (its data are the offset-free expert's, resting at -d_hat),
    and the answer replaces None in the hyperparameters (the checkpoint records it)."""
    from types import SimpleNamespace

    from mpc_clone.core.expert import ExpertSpec
    from mpc_clone.core.experts.registry import rests_at_zero

    def data(rests: bool) -> SimpleNamespace:
        return SimpleNamespace(expert_rests_at_zero=rests)

    d = 3 * N
    assert mlp_policy(d=d, observation="joint_error").goal_anchor is False  # no data: not decided
    observer = {"observer": {"gain": 0.2, "delay": 1, "dt": 0.05}}
    cases = (("joint_error", True, True), ("joint_error", False, False), ("cartesian", True, False),
             ("joint_error_observer", False, True))  # fmt: skip
    for observation, rests, anchored in cases:
        extra = observer if observation == "joint_error_observer" else {}
        model = mlp_policy(d=4 * N if extra else d, observation=observation, **extra)
        assert model.resolve_goal_anchor(data(rests)) is anchored and model.hparams.goal_anchor is anchored
        assert model.resolve_goal_anchor(data(not rests)) is anchored  # decided once
    explicit = mlp_policy(d=d, observation="joint_error", goal_anchor=False)
    assert explicit.resolve_goal_anchor(data(True)) is False
    assert rests_at_zero({"expert_params": ExpertSpec().to_json()})
    assert not rests_at_zero({"expert_params": ExpertSpec(offset_free=True).to_json()})
    # the NMPC rests at 0 on an arm without joint springs, not on one with them
    from mpc_clone.core.nmpc_expert import NMPCExpertSpec
    from mpc_clone.core.robot import Robot

    nmpc = {"expert_params": NMPCExpertSpec().to_json()}
    paper = Robot()
    assert rests_at_zero({**nmpc, **paper.header_attrs()})
    sprung = Robot(xml=paper.xml.replace('<joint name="joint2"', '<joint name="joint2" stiffness="2"', 1))
    assert sprung.xml != paper.xml
    assert not rests_at_zero({**nmpc, **sprung.header_attrs()})
