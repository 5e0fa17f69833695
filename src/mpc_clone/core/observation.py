"""Policy observations built from the raw robot state, shared by the training views and every runner.

Modes (SPEC section 6), for an arm of n joints:

* ``cartesian``       ``[q, qd, p_des]``                      (2n + 3, the paper)
* ``cartesian_error`` ``[q, qd, p_des, p_des - p_ee(q)]``     (2n + 6)
* ``joint_target``    ``[q, qd, q_des]``, q_des from IK once per target (3n)
* ``joint_error``     ``[q, qd, q_des - q]``, the joint-space error form of ``joint_target`` (3n)
* ``joint_error_observer`` ``[q, qd, q_des - q, d_hat]`` (4n): ``joint_error`` and the
  offset-free expert's disturbance estimate ``d_hat`` (:class:`~mpc_clone.core.observer.DisturbanceObserver`);
  with an observer that assumes an actuation delay, ``[q, qd]`` is the state the expert's MPC starts
  from, the measured one carried through the commands in flight (the data's ``predicted``)
* ``joint_track``     ``[q, qd, q_ref(t) - q, qd_ref(t), q_ref(t+o) - q for o in PREVIEW_OFFSETS]``
  (2n + n(2 + K)): a moving reference (core/task.py) and a preview of K future points
* ``cartesian_track`` ``[q, qd, p_ref(t) - p_ee, p_ref(t+o) - p_ee for o in PREVIEW_OFFSETS]``
  (2n + 3(1 + K))

The track modes read the episode's reference at the control step ``t`` through the same rule as
the expert (``Reference.window``: clipped at its end; a reference without preview, ``jump``,
repeats the current point). On an episode without a reference (the reach task) they are defined
with the constant target: ``q_ref`` = the IK joint goal, ``p_ref`` = the target, ``qd_ref`` = 0.

The window form stacks the last ``W`` states oldest first and appends the goal part once:
``[s_{t-W+1}, ..., s_t, goal_t]``; at an episode start the first state is repeated.

The observer mode's ``d_hat`` is, in training, the estimate the expert stored per step (the
data's ``disturbance``); in closed loop an observer per episode with the expert's gain, delay and
control period (:class:`~mpc_clone.core.observer.ObserverParams`), fed with the measured state
and the command the simulation executed last (``sim.last_command``), as the expert's own is.

Training (:func:`build_observations`, one whole episode) and closed loop
(:class:`ObservationBuilder`, one step of a batch of episodes) build the same numbers from the
same functions; a test holds the two side by side.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mpc_clone.core.observer import ObserverParams

OBS_MODES = ("cartesian", "cartesian_error", "joint_target", "joint_error", "joint_track", "cartesian_track")
OBS_MODES += ("joint_error_observer",)
# modes whose goal part needs the IK joint target of the episode (IK once per target at run time)
JOINT_GOAL_MODES = ("joint_target", "joint_error", "joint_error_observer")
# modes that end with the offset-free expert's disturbance estimate (a DisturbanceObserver at run time)
OBSERVER_MODES = ("joint_error_observer",)
# modes that read the episode's reference (and its preview) at the current control step
TRACK_MODES = ("joint_track", "cartesian_track")
# control steps ahead of the current one that the track modes show (the MPC's horizon is 20 steps)
PREVIEW_OFFSETS = (5, 10, 15, 20)


def check_mode(mode: str) -> None:
    if mode not in OBS_MODES:
        raise ValueError(f"observation must be one of {OBS_MODES}, got {mode!r}")


def goal_dim(mode: str, n: int) -> int:
    check_mode(mode)
    k = len(PREVIEW_OFFSETS)
    dims = {"cartesian": 3, "cartesian_error": 6, "joint_target": n, "joint_error": n, "joint_error_observer": 2 * n}
    return dims.get(mode) or {"joint_track": n * (2 + k), "cartesian_track": 3 * (1 + k)}[mode]


def obs_dim(mode: str, n: int, window: int = 1) -> int:
    """Observation size for ``n`` joints; ``window`` > 1 for the stacked-state form."""
    return window * 2 * n + goal_dim(mode, n)


def goal_features(
    mode: str, states: np.ndarray, targets: np.ndarray, ee_pos: np.ndarray, q_target: np.ndarray,
    disturbance: np.ndarray | None = None,
) -> np.ndarray:  # fmt: skip
    """Goal part ``(T, g)`` of the current states ``(T, 2n)``, targets ``(T, 3)``, end-effector
    positions ``(T, 3)`` and joint targets ``q_target`` (``(n,)`` per episode or ``(T, n)``); the
    observer mode also takes the disturbance estimates ``(T, n)``."""
    check_mode(mode)
    if mode in TRACK_MODES:
        raise ValueError(f"{mode} reads a reference: use track_features")
    if mode == "cartesian":
        return targets
    if mode == "cartesian_error":
        return np.concatenate([targets, targets - ee_pos], axis=-1)
    q_target = np.asarray(q_target)
    n = q_target.shape[-1]
    if q_target.ndim == 1:
        q_target = np.broadcast_to(q_target, (len(targets), n))
    if mode == "joint_target":
        return q_target
    error = q_target - states[..., :n]
    if mode not in OBSERVER_MODES:
        return error
    if disturbance is None:
        raise ValueError(f"{mode} needs the disturbance estimates (the offset-free expert's data, or an observer)")
    disturbance = np.asarray(disturbance)
    if disturbance.shape != error.shape:
        raise ValueError(f"{mode}: disturbance of shape {disturbance.shape}, expected {error.shape}")
    return np.concatenate([error, disturbance], axis=-1)


class Tracks:
    """The references of a batch of episodes, stacked for gathering by (episode, control step).

    Episode ``b`` is its :class:`~mpc_clone.core.task.Reference` (``positions``, ``joints``,
    ``velocities``, ``preview``), or, for an episode without one (``None``: the reach task), the
    constant reference of one point: ``targets[b]``, ``q_targets[b]``, zero velocity.

    Args:
        references: one per episode, ``None`` where the episode has no reference.
        targets: ``(B, 3)`` Cartesian targets (read where the reference is ``None``).
        q_targets: ``(B, n)`` IK joint targets (likewise).
    """

    def __init__(self, references, targets: np.ndarray, q_targets: np.ndarray):
        targets, q_targets = np.asarray(targets, dtype=float), np.asarray(q_targets, dtype=float)
        refs = list(references)
        b, n = len(refs), q_targets.shape[-1]
        self.lengths = np.array([1 if r is None else len(r) for r in refs], dtype=np.int64)
        self.preview = np.array([True if r is None else bool(r.preview) for r in refs])
        length = int(self.lengths.max()) if b else 1
        self.positions = np.zeros((b, length, 3))
        self.joints = np.zeros((b, length, n))
        self.velocities = np.zeros((b, length, n))
        for i, r in enumerate(refs):
            if r is None:
                self.positions[i, 0], self.joints[i, 0] = targets[i], q_targets[i]
            else:
                m = len(r)
                self.positions[i, :m], self.joints[i, :m], self.velocities[i, :m] = r.positions, r.joints, r.velocities

    def index(self, rows: np.ndarray, steps: np.ndarray, offsets) -> np.ndarray:
        """``(R, k)`` reference steps of ``steps + offsets`` (``Reference.window``'s rule per row)."""
        ahead = steps[:, None] + np.where(self.preview[rows][:, None], np.asarray(offsets)[None, :], 0)
        return np.clip(ahead, 0, self.lengths[rows][:, None] - 1)


def track_features(
    mode: str, states: np.ndarray, ee_pos: np.ndarray, tracks: Tracks, rows: np.ndarray, steps: np.ndarray
) -> np.ndarray:
    """Goal part ``(R, g)`` of a track mode for states ``(R, 2n)`` of episodes ``rows`` of
    ``tracks`` at control steps ``steps`` (both ``(R,)``)."""
    rows, steps = np.asarray(rows, dtype=np.int64), np.asarray(steps, dtype=np.int64)
    idx = tracks.index(rows, steps, (0, *PREVIEW_OFFSETS))
    r = rows[:, None]
    if mode == "joint_track":
        n = tracks.joints.shape[-1]
        q = states[:, None, :n]
        ahead = tracks.joints[r, idx] - q  # (R, 1 + K, n)
        parts = [ahead[:, 0], tracks.velocities[rows, idx[:, 0]], ahead[:, 1:].reshape(len(rows), -1)]
        return np.concatenate(parts, axis=1)
    if mode == "cartesian_track":
        return (tracks.positions[r, idx] - ee_pos[:, None, :]).reshape(len(rows), -1)
    raise ValueError(f"{mode!r} is not a track mode ({TRACK_MODES})")


def stack_window(states: np.ndarray, window: int) -> np.ndarray:
    """``(T, s)`` states to ``(T, window * s)``, oldest first, the first state repeated at the start."""
    t = len(states)
    idx = np.arange(t)[:, None] + np.arange(-window + 1, 1)[None, :]
    return states[np.clip(idx, 0, None)].reshape(t, -1)


def build_observations(
    mode: str,
    states: np.ndarray,
    targets: np.ndarray,
    ee_pos: np.ndarray,
    q_target: np.ndarray,
    window: int = 1,
    reference=None,
    steps: np.ndarray | None = None,
    disturbance: np.ndarray | None = None,
    predicted: np.ndarray | None = None,
) -> np.ndarray:
    """Observations ``(T, d)`` of one episode (or of a batch of single steps with ``window=1``).

    The track modes read ``reference`` (the episode's :class:`~mpc_clone.core.task.Reference`;
    ``None``: the constant target of each row, ``targets`` and ``q_target``) at the control steps
    ``steps`` (default ``0 .. T-1``: row ``t`` is step ``t`` of the episode). The observer mode
    reads ``disturbance`` ``(T, n)``, the estimate of each step (the data's ``disturbance``), and
    ``predicted`` ``(T, 2n)`` in place of ``states`` where given (an observer assuming a delay)."""
    if mode in OBSERVER_MODES and predicted is not None:
        states = np.asarray(predicted)
    if mode in TRACK_MODES:
        t = len(states)
        steps = np.arange(t) if steps is None else np.asarray(steps)
        if reference is None:  # one constant reference per row
            q = np.broadcast_to(np.asarray(q_target, dtype=float), (t, np.shape(q_target)[-1]))
            tracks, rows, steps = Tracks([None] * t, np.asarray(targets), q), np.arange(t), np.zeros(t, np.int64)
        else:
            tracks, rows = Tracks([reference], np.zeros((1, 3)), np.zeros((1, reference.joints.shape[1]))), np.zeros(t)
        goal = track_features(mode, np.asarray(states), np.asarray(ee_pos), tracks, rows, steps)
    else:
        goal = goal_features(mode, states, targets, ee_pos, q_target, disturbance)
    s = stack_window(states, window) if window > 1 else states
    return np.concatenate([s, goal], axis=-1)


class ObservationBuilder:
    """Closed-loop observations of a batch of episodes, one control step at a time.

    Holds the state history of the window form: call :meth:`reset` at the start of a batch of
    episodes, then :meth:`__call__` once per control step with the current states. Step ``t`` of
    an episode gives exactly row ``t`` of :func:`build_observations` on that episode. The track
    modes read each episode's reference at the control step given per call (the simulations'
    ``step_index``), else at the builder's own count of calls since :meth:`reset`. The observer
    mode runs one :class:`~mpc_clone.core.observer.DisturbanceObserver` per episode, reset with
    the batch, fed per call with the measured states and the commands the simulations executed
    last (``executed``: ``sim.last_command``, None before the first), the expert's own sequence.

    Args:
        mode: observation mode.
        window: stacked states (1: none).
        observer: the observer mode's parameters (gain, delay, dt: a record or
            :class:`~mpc_clone.core.observer.ObserverParams`); required by it, ignored otherwise.
    """

    def __init__(self, mode: str, window: int = 1, observer: ObserverParams | dict | None = None):
        check_mode(mode)
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.mode, self.window = mode, int(window)
        self.observer: ObserverParams | None = None
        if mode in OBSERVER_MODES:
            if observer is None:
                raise ValueError(
                    f"the {mode} observation needs the offset-free expert's observer parameters (gain, delay, dt),"
                    " which the policy's checkpoint or export manifest records"
                )
            self.observer = ObserverParams.from_dict(observer)
        self._observers: list = []
        self._history: np.ndarray | None = None
        self._targets = self._q_targets = np.zeros((0, 3))
        self._tracks: Tracks | None = None
        self._count = 0

    def reset(self, targets: np.ndarray, q_targets: np.ndarray, references=None) -> None:
        """New batch of episodes with Cartesian ``targets (B, 3)``, IK joint targets ``(B, n)`` and
        (track modes) their references (one per episode, ``None`` for a reach episode; all
        ``None`` when not given)."""
        self._targets = np.asarray(targets, dtype=float)
        self._q_targets = np.asarray(q_targets, dtype=float)
        self._history = None
        self._count = 0
        if self.observer is not None:
            self._observers = [self.observer.make(self._q_targets.shape[-1]) for _ in range(len(self._targets))]
        if self.mode in TRACK_MODES:
            refs = [None] * len(self._targets) if references is None else list(references)
            if len(refs) != len(self._targets):
                raise ValueError(f"{len(refs)} references for {len(self._targets)} episodes")
            self._tracks = Tracks(refs, self._targets, self._q_targets)

    def __call__(
        self, states: np.ndarray, ee_pos: np.ndarray, steps: np.ndarray | None = None,
        executed: Sequence[np.ndarray | None] | None = None,
    ) -> np.ndarray:  # fmt: skip
        """Observations ``(B, d)`` for the current ``states (B, 2n)`` and ``ee_pos (B, 3)`` at the
        control steps ``steps (B,)`` of the episodes (default: the calls since :meth:`reset`); the
        observer mode updates its observers with ``executed`` (per episode, the command executed
        in the last period, None before the first; not given: none, the estimates are held)."""
        t = np.full(len(states), self._count, dtype=np.int64) if steps is None else np.asarray(steps, np.int64)
        self._count += 1
        d_hat = None
        if self.mode in OBSERVER_MODES:  # the state the expert's MPC would start from, and the estimate
            d_hat, states = self._estimate(states, executed)
        if self.window > 1:
            if self._history is None:
                self._history = np.repeat(states[:, None], self.window, axis=1)
            else:
                self._history = np.concatenate([self._history[:, 1:], states[:, None]], axis=1)
            state_part = self._history.reshape(len(states), -1)
        else:
            state_part = states
        if self.mode in TRACK_MODES:
            if self._tracks is None:
                raise ValueError("reset the builder with the episodes before the first step")
            goal = track_features(self.mode, states, ee_pos, self._tracks, np.arange(len(states)), t)
        else:
            goal = goal_features(self.mode, states, self._targets, ee_pos, self._q_targets, d_hat)
        return np.concatenate([state_part, goal], axis=1)

    def _estimate(self, states: np.ndarray, executed) -> tuple[np.ndarray, np.ndarray]:
        """The observers' estimates ``(B, n)`` at ``states``, and the states carried through the
        commands in flight (``states`` itself unless the observer assumes a delay)."""
        if len(self._observers) != len(states):
            raise ValueError(f"{len(states)} states for {len(self._observers)} observers: reset the builder first")
        executed = [None] * len(states) if executed is None else list(executed)
        out = np.zeros((len(states), len(self._observers[0].d) if self._observers else 0))
        predicted = np.array(states, dtype=float) if self.observer.delay else np.asarray(states)
        with np.errstate(all="ignore"):  # a failed episode's NaN state must not warn or stop the batch
            for b, (obs, x, u) in enumerate(zip(self._observers, np.asarray(states, float), executed, strict=True)):
                out[b] = obs.update(x, u)
                if self.observer.delay:  # as the expert: after the update, before the decision
                    predicted[b] = obs.predict(x)
                # the next update replaces this entry with the command the simulation executed
                obs.record(x, np.zeros(obs.n) if u is None else u)
        return out, predicted
