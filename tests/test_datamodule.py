from types import SimpleNamespace

import h5py
import numpy as np
import pytest
import torch

from mpc_clone.core.dataset import iter_episodes
from mpc_clone.datamodules import MPCDataModule, split_episodes


def _dm(path, **kw):
    dm = MPCDataModule(path if isinstance(path, list) else str(path), **kw)
    dm.setup("fit")
    return dm


def test_dims_known_before_setup(tiny_dataset):
    assert MPCDataModule(str(tiny_dataset)).obs_dim == 9
    assert MPCDataModule(str(tiny_dataset), view="window", window=5).obs_dim == 33
    assert MPCDataModule(str(tiny_dataset), observation="cartesian_error").obs_dim == 12
    assert MPCDataModule(str(tiny_dataset), observation="joint_target").obs_dim == 9
    assert MPCDataModule(str(tiny_dataset)).act_dim == 3


def test_window_is_one_state_outside_the_window_view(tiny_dataset):
    """``dm.window`` is what the CLI links to the model: W in the window view, 1 in the others."""
    assert MPCDataModule(str(tiny_dataset), view="window", window=3).window == 3
    for view in ("flat", "sequence"):
        dm = MPCDataModule(str(tiny_dataset), view=view, window=5)
        assert dm.window == 1 and dm.state_dim == 6
        assert dm.hparams.window == 5  # the argument as given (the config), not what the model gets


def test_split_is_by_episode_seeded_and_complete(tiny_dataset):
    dm = _dm(tiny_dataset)
    s = dm.splits
    assert len(s["train"]) == 16 and len(s["val"]) == 2 and len(s["test"]) == 2
    assert sorted(s["train"] + s["val"] + s["test"]) == [(0, i) for i in range(20)]  # groups (seed, index)
    assert split_episodes([(0, i) for i in range(20)], 0.1, 0.1, 0) == s
    assert split_episodes([(0, i) for i in range(20)], 0.1, 0.1, 1) != s
    # the same split as plain indices would get: keys sort the same, the permutation is positional
    assert [i for _, i in s["test"]] == split_episodes(list(range(20)), 0.1, 0.1, 0)["test"]


def test_flat_view_rows_are_the_episodes_steps(tiny_dataset):
    dm = _dm(tiny_dataset)
    recs = {(r.attrs["seed"], r.index): r for r in iter_episodes(tiny_dataset)}
    train = dm.split_tensors("train")
    assert train["obs"].shape == (16 * 30, 9) and train["act"].shape == (16 * 30, 3)
    first = recs[dm.splits["train"][0]]
    np.testing.assert_allclose(train["obs"][:30, :6].numpy(), first.states)
    np.testing.assert_allclose(train["obs"][:30, 6:].numpy(), first.targets)
    np.testing.assert_allclose(train["act"][:30].numpy(), first.actions)


def test_window_view_stacks_oldest_first_and_pads_with_the_first_state(tiny_dataset):
    dm = _dm(tiny_dataset, view="window", window=5)
    first = {(r.attrs["seed"], r.index): r for r in iter_episodes(tiny_dataset)}[dm.splits["train"][0]]
    obs = dm.split_tensors("train")["obs"][:30].numpy()
    assert obs.shape == (30, 33)
    windows = obs[:, :30].reshape(30, 5, 6)
    np.testing.assert_allclose(windows[0], np.repeat(first.states[:1], 5, axis=0))  # start: repeated
    np.testing.assert_allclose(windows[2], np.concatenate([first.states[:1]] * 3 + [first.states[1:3]]))
    np.testing.assert_allclose(windows[10], first.states[6:11])
    np.testing.assert_allclose(obs[:, 30:], first.targets)  # the goal once


def test_sequence_view_pads_and_masks(tiny_dataset):
    dm = _dm(tiny_dataset, view="sequence", batch_size=4)
    train = dm.split_tensors("train")
    assert train["obs"].shape == (16, 30, 9) and train["mask"].shape == (16, 30)
    assert bool(train["mask"].all())
    batch = next(iter(dm.train_dataloader()))
    assert batch["obs"].shape == (4, 30, 9) and batch["mask"].dtype == torch.bool


def test_observation_modes(tiny_dataset):
    rec = {(r.attrs["seed"], r.index): r for r in iter_episodes(tiny_dataset)}
    dm = _dm(tiny_dataset, observation="cartesian_error")
    first = rec[dm.splits["train"][0]]
    obs = dm.split_tensors("train")["obs"][:30].numpy()
    np.testing.assert_allclose(obs[:, 9:], first.targets - first.ee_pos, atol=1e-6)
    dm = _dm(tiny_dataset, observation="joint_target")
    obs = dm.split_tensors("train")["obs"][:30].numpy()
    np.testing.assert_allclose(obs[:, 6:], np.tile(first.q_target, (30, 1)), atol=1e-6)
    dm = _dm(tiny_dataset, observation="joint_error")
    obs = dm.split_tensors("train")["obs"][:30].numpy()
    np.testing.assert_allclose(obs[:, 6:], first.q_target - first.states[:, :3], atol=1e-6)


def test_flagged_steps_never_reach_a_batch(tiny_dataset, tmp_path):
    path = tmp_path / "flagged.h5"
    path.write_bytes(tiny_dataset.read_bytes())
    with h5py.File(path, "a") as f:
        for name in f["episodes"]:
            v = f["episodes"][name]["valid"]
            v[5:10] = False  # pretend the MPC failed on five steps of every episode
    flat = _dm(path)
    assert len(flat.split_tensors("train")["obs"]) == 16 * 25
    seq = _dm(path, view="sequence")
    assert int(seq.split_tensors("train")["mask"].sum()) == 16 * 25
    assert not bool(seq.split_tensors("train")["mask"][:, 5:10].any())


def test_normalization_stats_come_from_the_training_split(tiny_dataset):
    dm = _dm(tiny_dataset)
    train = dm.split_tensors("train")
    stats = dm.normalization_stats()
    torch.testing.assert_close(stats["obs_mean"].float(), train["obs"].mean(0))
    torch.testing.assert_close(stats["act_std"].float(), train["act"].std(0))


def test_noise_is_fresh_per_batch_and_never_in_place(tiny_dataset):
    dm = _dm(tiny_dataset)
    stored = {k: v.clone() for k, v in dm.split_tensors("train").items()}
    dm.trainer = SimpleNamespace(training=True)
    batch = next(iter(dm.train_dataloader()))
    raw = {k: v.clone() for k, v in batch.items()}
    a = dm.on_after_batch_transfer(batch, 0)
    b = dm.on_after_batch_transfer(batch, 0)
    for k in ("obs", "act"):
        torch.testing.assert_close(batch[k], raw[k])  # the batch itself is untouched
        torch.testing.assert_close(dm.split_tensors("train")[k], stored[k])  # and so is the store
        assert not torch.equal(a[k], b[k])  # fresh noise each time
    # noise only on the state part of the observation, with the configured scale
    torch.testing.assert_close(a["obs"][:, 6:], raw["obs"][:, 6:])
    assert 0.005 < float((a["obs"][:, :6] - raw["obs"][:, :6]).std()) < 0.02
    dm.trainer = SimpleNamespace(training=False)
    assert dm.on_after_batch_transfer(batch, 0) is batch  # no noise outside training


def test_max_samples_takes_whole_training_episodes(tiny_dataset):
    dm = _dm(tiny_dataset, max_samples=100)
    n = len(dm.split_tensors("train")["obs"])
    assert n == 120  # 4 whole episodes of 30 steps reach 100
    assert len(dm.splits["train"]) == 4
    full = _dm(tiny_dataset)
    assert set(dm.splits["train"]) <= set(full.splits["train"])
    assert dm.splits["val"] == full.splits["val"] and dm.splits["test"] == full.splits["test"]


def test_bad_arguments_are_named(tiny_dataset, tmp_path):
    with pytest.raises(ValueError, match="view must be one of"):
        MPCDataModule(str(tiny_dataset), view="image")
    with pytest.raises(ValueError, match="observation must be one of"):
        MPCDataModule(str(tiny_dataset), observation="pixels")
    from mpc_clone.core.dataset import DatasetError

    with pytest.raises(DatasetError, match="dataset not found"):
        MPCDataModule(str(tmp_path / "none.h5"))


def test_added_origins_train_only_and_held_out_groups_stay_out(tiny_dataset, tmp_path, paper_robot):
    """A DART file of the same seed shares the expert's groups: its copies of held-out episodes are
    not trained on, and validation/test stay the expert's own episodes."""
    from dataclasses import replace

    from mpc_clone.core.generation import PROFILES, generate

    dart = tmp_path / "dart.h5"
    generate(dart, 20, seed=0, robot=paper_robot, profile=replace(PROFILES["coverage"], steps=30, dart_noise=1.0))
    base, both = _dm(tiny_dataset), _dm([str(tiny_dataset), str(dart)])
    assert both.splits == base.splits
    for split in ("val", "test"):
        torch.testing.assert_close(both.split_tensors(split)["obs"], base.split_tensors(split)["obs"])
    assert len(both.split_tensors("train")["obs"]) == 2 * len(base.split_tensors("train")["obs"])


def test_loaders_keep_their_batch_size_when_lightning_shards_them_for_ddp(tiny_dataset):
    """Under DDP Lightning rebuilds each loader with a DistributedSampler (the function below is the
    one its strategy calls): every rank must still get batches of batch_size rows. (A BatchSampler
    passed as the loader's sampler was replaced whole: DDP trained on batches of one row.)"""
    from lightning.pytorch.utilities.data import _update_dataloader
    from torch.utils.data import DistributedSampler

    dm = _dm(tiny_dataset, batch_size=30)
    for loader, rows in ((dm.train_dataloader(), 16 * 30), (dm.val_dataloader(), 2 * 30)):
        assert [len(b["obs"]) for b in loader] == [30] * (rows // 30)
        for rank in (0, 1):
            shard = DistributedSampler(loader.dataset, num_replicas=2, rank=rank, shuffle=False)
            batches = list(_update_dataloader(loader, shard))
            assert [tuple(b["obs"].shape) for b in batches] == [(30, 9)] * (rows // 60)
            assert all(b["act"].shape == (30, 3) for b in batches)


def test_every_split_with_a_positive_fraction_gets_an_episode():
    """round(0.1 * n) is 0 below 6 episodes: such files trained with an empty validation split (no
    best checkpoint, no word). Now each held-out split gets at least one episode; every split that
    rounding already made non-empty is unchanged."""
    from mpc_clone.core.errors import InputError
    from mpc_clone.datamodules import split_sizes

    assert split_sizes(20, 0.1, 0.1) == (16, 2, 2)
    assert split_sizes(4, 0.1, 0.1) == (2, 1, 1) and split_sizes(5, 0.1, 0.1) == (3, 1, 1)
    assert split_sizes(3, 0.1, 0.1) == (1, 1, 1) and split_sizes(2, 0.1, 0.0) == (1, 1, 0)
    assert split_sizes(4, 0.0, 0.0) == (4, 0, 0)  # a fraction of 0 is an empty split on purpose
    for n in range(6, 300):
        old = (n - round(0.1 * n) - round(0.1 * n), round(0.1 * n), round(0.1 * n))
        assert split_sizes(n, 0.1, 0.1) == old
    with pytest.raises(InputError, match="2 episode\\(s\\) are too few .* needs at least 3"):
        split_sizes(2, 0.1, 0.1)
    with pytest.raises(InputError, match="--data.val_fraction 0.9 and --data.test_fraction 0.2"):
        split_sizes(20, 0.9, 0.2)
    keys = [(0, i) for i in range(4)]
    s = split_episodes(keys, 0.1, 0.1, 0)
    assert sorted(s["train"] + s["val"] + s["test"]) == keys and len(s["val"]) == len(s["test"]) == 1
