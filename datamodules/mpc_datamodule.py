"""LightningDataModule over an HDF5 expert dataset: flat, sequence and window views.

* ``flat`` (paper Eq. 10): every valid step is an i.i.d. sample ``obs -> action``.
* ``sequence`` (Eq. 11): one episode per item, right-padded, with a mask (False on padding and
  on steps the expert flagged as failed).
* ``window`` (Eq. 12): the current and previous W-1 states plus the goal once; episode starts
  are padded by repeating the first state.

Data is read once in ``setup()`` into tensors; batches are gathered by index from those tensors
(no per-sample Python ``__getitem__``). The split is by episode, seeded, and derivable from
``(episode keys, split_seed, fractions)``, so ``test`` sees the episodes ``fit`` held out.
Augmentation noise is drawn fresh for every training batch, on a copy.

Several files (expert data of several seeds, DART, relabelled states, DAgger rounds) are read
together. The split is over *episode groups* ``(seed, index)``: the episodes of every origin
made from the same seeded target and start share one group, so a relabelled copy or a DART
rollout of a held-out episode never reaches training. Validation and test hold the expert's own
episodes of their groups only (the same held-out set whatever data was added), training holds
every origin of its groups.
"""

from __future__ import annotations

import lightning.pytorch as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from mpc_clone.core.dataset import EpisodeRecord, episodes_without, iter_episodes, resolve_paths, validate
from mpc_clone.core.errors import InputError
from mpc_clone.core.experts.registry import header_observer, rests_at_zero
from mpc_clone.core.observation import OBS_MODES, OBSERVER_MODES, build_observations, obs_dim

VIEWS = ("flat", "sequence", "window")


class _IndexedTensors(Dataset):
    """Rows of in-memory tensors, fetched a whole batch at a time.

    The DataLoader's batch sampler hands ``__getitems__`` the batch's row indices and gets the
    batch back as one gather per tensor (no per-sample Python ``__getitem__`` and no collation of
    samples). The loader is a plain ``DataLoader(batch_size=..., shuffle=...)``, so Lightning can
    swap its sampler for a ``DistributedSampler`` under DDP and each rank still gets batches of
    ``batch_size`` rows of its own shard (a ``BatchSampler`` passed as the loader's *sampler*, as
    before, was replaced whole: every DDP batch was one row).
    """

    def __init__(self, tensors: dict[str, torch.Tensor]):
        self.tensors = tensors
        self.length = len(next(iter(tensors.values())))

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, row: int) -> dict[str, torch.Tensor]:
        return {k: v[row] for k, v in self.tensors.items()}

    def __getitems__(self, rows: list[int]) -> dict[str, torch.Tensor]:
        idx = torch.as_tensor(rows, dtype=torch.long)
        return {k: v[idx] for k, v in self.tensors.items()}


def _whole_batch(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The loader's ``collate_fn``: ``__getitems__`` already returns the batch."""
    return batch


def split_sizes(n: int, val_fraction: float, test_fraction: float) -> tuple[int, int, int]:
    """``(train, val, test)`` episode counts of a split of ``n``: ``round(fraction * n)`` for each
    held-out split, and at least one episode for a positive fraction (so a small file never gets an
    empty validation split, on which no checkpoint is ever selected). Refused with one
    :class:`~mpc_clone.core.errors.InputError` when that leaves no training episode."""
    if not (0 <= val_fraction < 1 and 0 <= test_fraction < 1 and val_fraction + test_fraction < 1):
        raise InputError(
            f"--data.val_fraction {val_fraction} and --data.test_fraction {test_fraction}: each must be in [0, 1)"
            " and their sum below 1"
        )
    n_val = max(int(round(val_fraction * n)), 1 if val_fraction > 0 else 0)
    n_test = max(int(round(test_fraction * n)), 1 if test_fraction > 0 else 0)
    if n - n_val - n_test < 1:
        needed = 1 + (val_fraction > 0) + (test_fraction > 0)
        raise InputError(
            f"{n} episode(s) are too few for a split with --data.val_fraction {val_fraction} and --data.test_fraction"
            f" {test_fraction}: it needs at least {needed} (one per split); generate more episodes or set a"
            " fraction to 0"
        )
    return n - n_val - n_test, n_val, n_test


def split_episodes(keys: list, val_fraction: float, test_fraction: float, seed: int) -> dict[str, list]:
    """Seeded split of episode keys (ints or tuples) into train / val / test (sorted lists); the
    sizes are :func:`split_sizes`."""
    ordered = sorted(keys)
    _, n_val, n_test = split_sizes(len(ordered), val_fraction, test_fraction)
    order = [ordered[i] for i in np.random.default_rng(seed).permutation(len(ordered))]
    return {
        "test": sorted(order[:n_test]),
        "val": sorted(order[n_test : n_test + n_val]),
        "train": sorted(order[n_test + n_val :]),
    }


def group_of(rec: EpisodeRecord) -> tuple[int, int]:
    """The split group of an episode: its seeded target and start, ``(seed, index)``."""
    _, _, seed, index = rec.key
    return seed, index


class MPCDataModule(L.LightningDataModule):
    """Expert demonstrations for behaviour cloning.

    Args:
        path: HDF5 file, list of files, or directory of shard files.
        view: ``flat``, ``sequence`` or ``window``.
        window: states per window-view sample (paper: 5); the other views have one state per
            sample, so ``self.window`` (what the CLI links to the model) is 1 for them.
        observation: goal part of the input, one of ``core.observation.OBS_MODES``: ``cartesian``
            (paper), ``cartesian_error``, ``joint_target``, ..., ``joint_track`` and
            ``cartesian_track`` (a moving task's reference and its preview, from the stored reference),
            ``joint_error_observer`` (``joint_error`` and the offset-free expert's stored
            disturbance estimate: data of that expert only; ``observer_params`` is its observer)
        batch_size: samples (flat/window) or episodes (sequence) per batch.
        val_fraction: fraction of episodes held out for validation.
        test_fraction: fraction of episodes held out for testing.
        split_seed: seed of the episode split.
        max_samples: use a random subset of the training episodes (chosen by episode, seeded by
            ``split_seed``) with about this many steps; all when ``None`` (paper's data-scale study).
        state_noise_std: Gaussian noise on the state part of training observations (paper: 0.01).
        action_noise_std: Gaussian noise on training labels (paper: 0.005).
        num_workers: DataLoader worker processes (0: batches are gathered in the main process,
            which is the fastest for in-memory tensors).
    """

    def __init__(
        self,
        path: str | list[str],
        view: str = "flat",
        window: int = 5,
        observation: str = "cartesian",
        batch_size: int = 64,
        val_fraction: float = 0.1,
        test_fraction: float = 0.1,
        split_seed: int = 0,
        max_samples: int | None = None,
        state_noise_std: float = 0.01,
        action_noise_std: float = 0.005,
        num_workers: int = 0,
    ) -> None:
        super().__init__()
        # checked here, before a Trainer or an MLflow run exists, each as one message naming its flag
        if view not in VIEWS:
            raise InputError(f"--data.view must be one of {', '.join(VIEWS)}, got {view!r}")
        if observation not in OBS_MODES:
            raise InputError(f"--data.observation must be one of {', '.join(OBS_MODES)}, got {observation!r}")
        if view == "window" and window < 1:
            raise InputError(f"--data.window must be >= 1, got {window}")
        if batch_size < 1:
            raise InputError(f"--data.batch_size must be >= 1, got {batch_size}")
        if max_samples is not None and max_samples < 1:
            raise InputError(f"--data.max_samples must be >= 1 (or null for all), got {max_samples}")
        if state_noise_std < 0 or action_noise_std < 0:
            raise InputError(
                f"--data.state_noise_std ({state_noise_std}) and --data.action_noise_std ({action_noise_std}) must"
                " be >= 0"
            )
        self.save_hyperparameters()
        self.path = path
        window = window if view == "window" else 1  # one state per sample in the other views
        self.view, self.window, self.observation = view, window, observation
        self.batch_size = batch_size
        self.val_fraction, self.test_fraction, self.split_seed = val_fraction, test_fraction, split_seed
        self.max_samples = max_samples
        self.state_noise_std, self.action_noise_std = state_noise_std, action_noise_std
        self.num_workers = num_workers
        # validated here, before a Trainer or an MLflow run exists: bad data fails with one message
        # and leaves nothing behind; the header gives obs_dim/act_dim for the CLI's argument links
        self.info = validate(path)
        # the split is over episode groups, at most one per episode: too few episodes fail here
        split_sizes(self.info.episodes, val_fraction, test_fraction)
        header = self.info.header
        self.header = header
        self.n_joints = int(header["n_joints"])
        self.obs_dim = obs_dim(observation, self.n_joints, window)
        self.act_dim = self.n_joints
        self.state_dim = 2 * self.n_joints * window
        self.splits: dict[str, list[tuple[int, int]]] | None = None  # split -> groups (seed, index)
        self.fingerprint: str = self.info.fingerprint
        # the expert commands 0 at rest on its goal: a joint_error policy is anchored there by default
        self.expert_rests_at_zero = rests_at_zero(header)
        # the observer mode: the expert's observer, which the policy (checkpoint, export) must run
        self.observer_params: dict | None = None
        if observation in OBSERVER_MODES:
            what = f"--data.observation {observation}"
            self.observer_params = header_observer(header, what).to_dict()
            lacking, total = episodes_without(path, "disturbance")
            if lacking:
                raise InputError(
                    f"{what}: {len(lacking)} of {total} episodes store no disturbance estimates (first:"
                    f" {lacking[0]}; relabelled and DAgger files, and offset-free data written before the"
                    " estimates were recorded, have none): regenerate with `mpc-clone generate --expert-option"
                    " offset_free=true`"
                )
            delay = self.observer_params["delay"]
            lacking, total = episodes_without(path, "predicted") if delay else ([], 0)
            if lacking:
                raise InputError(
                    f"{what}: {len(lacking)} of {total} episodes store no predicted states (first: {lacking[0]}),"
                    f" which an observer assuming {delay} period(s) of delay starts its MPC"
                    " from (data written before they were recorded): regenerate with `mpc-clone generate"
                    " --expert-option offset_free=true`"
                )
        self._data: dict[str, dict[str, torch.Tensor]] = {}
        self._stats: dict[str, torch.Tensor] | None = None

    # ------------------------------------------------------------------ loading
    def prepare_data(self) -> None:
        resolve_paths(self.path)  # fail early with a clear message on a missing path

    def setup(self, stage: str | None = None) -> None:
        if self._data:
            return
        # validated in __init__: read without checking every episode a second time
        records = list(iter_episodes(self.path, check=False))
        groups: dict[tuple[int, int], list[EpisodeRecord]] = {}
        for rec in records:
            groups.setdefault(group_of(rec), []).append(rec)
        splits = split_episodes(list(groups), self.val_fraction, self.test_fraction, self.split_seed)
        if self.max_samples is not None:
            splits["train"] = self._subset(splits["train"], groups)
        self.splits = splits
        held_out = "expert" if any(r.key[0] == "expert" for r in records) else None
        for name, keys in splits.items():
            recs = [r for g in keys for r in groups[g] if name == "train" or held_out in (None, r.key[0])]
            self._data[name] = self._tensors(recs)
        self._stats = self._compute_stats(self._data["train"])

    def _subset(self, train: list, groups: dict) -> list:
        order = [train[i] for i in np.random.default_rng(self.split_seed + 1).permutation(len(train))]
        chosen, total = [], 0
        for g in order:
            if total >= self.max_samples:
                break
            chosen.append(g)
            total += sum(int(np.count_nonzero(r.valid)) for r in groups[g])
        return sorted(chosen)

    def _episode_obs(self, rec: EpisodeRecord) -> np.ndarray:
        # the track modes read the episode's stored reference (reach episodes: the constant target)
        return build_observations(
            self.observation, rec.states, rec.targets, rec.ee_pos, rec.q_target, self.window,
            reference=rec.reference, disturbance=rec.disturbance, predicted=rec.predicted,
        )  # fmt: skip

    def _tensors(self, recs: list[EpisodeRecord]) -> dict[str, torch.Tensor]:
        d, n = self.obs_dim, self.act_dim
        if self.view == "sequence":
            t_max = max((len(r) for r in recs), default=1)
            obs = np.zeros((len(recs), t_max, d), np.float32)
            act = np.zeros((len(recs), t_max, n), np.float32)
            mask = np.zeros((len(recs), t_max), bool)
            for i, r in enumerate(recs):
                obs[i, : len(r)] = self._episode_obs(r)
                act[i, : len(r)] = r.actions
                mask[i, : len(r)] = r.valid
            return {
                "obs": torch.from_numpy(obs),
                "act": torch.from_numpy(act),
                "mask": torch.from_numpy(mask),
            }
        obs_parts, act_parts = [], []
        for r in recs:
            keep = r.valid.astype(bool)  # flagged steps never reach a batch
            obs_parts.append(self._episode_obs(r)[keep])
            act_parts.append(r.actions[keep])
        obs = np.concatenate(obs_parts) if obs_parts else np.zeros((0, d))
        act = np.concatenate(act_parts) if act_parts else np.zeros((0, n))
        return {
            "obs": torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32)),
            "act": torch.from_numpy(np.ascontiguousarray(act, dtype=np.float32)),
        }

    @staticmethod
    def _compute_stats(train: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        obs, act = train["obs"], train["act"]
        if "mask" in train:
            obs, act = obs[train["mask"]], act[train["mask"]]
        if len(obs) < 2:
            raise InputError("the training split has fewer than 2 valid steps: generate more episodes")
        return {
            "obs_mean": obs.mean(0).double(),
            "obs_std": obs.std(0).double(),
            "act_mean": act.mean(0).double(),
            "act_std": act.std(0).double(),
            "act_min": act.min(0).values.double(),
            "act_max": act.max(0).values.double(),
        }

    def normalization_stats(self) -> dict[str, torch.Tensor]:
        """Observation and action mean/std and the label range of the training split (valid steps only)."""
        if self._stats is None:
            self.setup()
        assert self._stats is not None
        return self._stats

    def split_tensors(self, split: str) -> dict[str, torch.Tensor]:
        """The stored (noise-free) tensors of ``train``, ``val`` or ``test``."""
        if not self._data:
            self.setup()
        return self._data[split]

    # ------------------------------------------------------------------ loaders
    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        # the DataLoader's own RandomSampler/SequentialSampler and BatchSampler (so Lightning can put
        # a DistributedSampler in their place under DDP, keeping batch_size); batches via __getitems__
        return DataLoader(
            _IndexedTensors(self.split_tensors(split)),
            batch_size=self.batch_size,
            shuffle=shuffle,
            collate_fn=_whole_batch,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)

    def on_after_batch_transfer(self, batch: dict[str, torch.Tensor], dataloader_idx: int) -> dict:
        """Training augmentation: fresh noise per batch on a copy; stored tensors never change."""
        trainer = self.trainer
        if trainer is None or not trainer.training:
            return batch
        out = dict(batch)
        if self.state_noise_std > 0:
            obs = batch["obs"].clone()
            s = self.state_dim
            obs[..., :s] += self.state_noise_std * torch.randn_like(obs[..., :s])
            out["obs"] = obs
        if self.action_noise_std > 0:
            out["act"] = batch["act"] + self.action_noise_std * torch.randn_like(batch["act"])
        return out
