"""Off-screen rendering of episodes to a GIF, and the graceful path without an OpenGL backend."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image, ImageSequence

from mpc_clone.core import render

TARGET = np.array([0.3, 0.2, 0.6])


def _episodes(n_frames: int = 5) -> list[tuple[np.ndarray, np.ndarray]]:
    """Two episodes of the paper arm sweeping its joints (full qpos, nq == 3) and a fixed target."""
    q = np.linspace([0.0, 0.0, 0.0], [1.0, 0.8, 1.2], n_frames)
    return [(q, TARGET), (q[::-1].copy(), TARGET)]


def _green(frame: np.ndarray) -> np.ndarray:
    """Mask of the marker's green (the arm's teal link has a strong blue component)."""
    f = frame.astype(int)
    return (f[..., 1] > 120) & (f[..., 0] < 60) & (f[..., 2] < 60)


def test_no_backend_returns_none_and_says_so_once(paper_robot, tmp_path, monkeypatch, caplog, capsys):
    monkeypatch.setattr(render, "available_backend", lambda: None)
    monkeypatch.setattr(render, "_warned", False)
    with caplog.at_level("WARNING", logger="mpc_clone.core.render"):
        assert render.render_episodes(paper_robot, _episodes(), tmp_path / "a.gif") is None
        assert render.render_episodes(paper_robot, _episodes(), tmp_path / "b.gif") is None
    assert [r.getMessage() for r in caplog.records] == [render.NO_BACKEND_MESSAGE]
    assert capsys.readouterr().out == ""  # library code logs; it never prints
    assert not list(tmp_path.iterdir())


def test_disabled_gl_in_fresh_process_skips_rendering(tmp_path):
    """MUJOCO_GL=disable is respected: the real probe path returns None, one line on stderr, no file."""
    code = (
        "import numpy as np\n"
        "from mpc_clone.core import render\n"
        "from mpc_clone.core.robot import Robot\n"
        "assert render.available_backend() is None\n"
        "eps = [(np.zeros((3, 3)), np.zeros(3))]\n"
        f"assert render.render_episodes(Robot(), eps, {str(tmp_path / 'a.gif')!r}) is None\n"
        f"assert render.render_episodes(Robot(), eps, {str(tmp_path / 'b.gif')!r}) is None\n"
    )
    env = dict(os.environ, MUJOCO_GL="disable")
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip() == render.NO_BACKEND_MESSAGE
    assert not list(tmp_path.iterdir())


def test_render_gif_of_two_episodes(paper_robot, tmp_path):
    backend = render.available_backend()
    if backend is None:
        pytest.skip("no off-screen OpenGL backend (EGL/OSMesa) on this machine; see docs/render.md")
    path = render.render_episodes(paper_robot, _episodes(5), tmp_path / "sub" / "motion.gif", width=160, height=120)
    assert path == tmp_path / "sub" / "motion.gif" and path.is_file()

    with Image.open(path) as gif:
        assert gif.size == (160, 120)
        frames = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(gif)]
    assert len(frames) == 10
    assert all(f.shape == (120, 160, 3) for f in frames)
    assert any(not np.array_equal(frames[0], f) for f in frames[1:5])  # the arm moves within an episode
    assert all(_green(f).sum() > 5 for f in frames)  # the target marker is drawn in every frame

    # the marker is what makes the green: the same render without it has (almost) none
    eps = _episodes(2)[:1]
    with_marker = render.render_frames(paper_robot, eps, width=160, height=120, label=False)
    without = render.render_frames(paper_robot, eps, width=160, height=120, label=False, marker=False)
    assert len(with_marker) == 2 and with_marker[0].shape == (120, 160, 3)
    assert _green(with_marker[0]).sum() > _green(without[0]).sum() + 5


def test_arm_joint_angles_expand_to_full_qpos(two_link_robot):
    """A (T, n) array of arm angles is placed into qpos0 (the two-link model also has a free prop: nq=9)."""
    robot = two_link_robot
    angles = np.array([[0.1, -0.2], [0.3, 0.4]])
    full = render._full_qpos(robot, angles)
    assert full.shape == (2, robot.model.nq)
    np.testing.assert_allclose(full[:, robot.qpos_idx], angles)
    np.testing.assert_allclose(np.delete(full, robot.qpos_idx, axis=1)[0], np.delete(robot.model.qpos0, robot.qpos_idx))
    with pytest.raises(ValueError, match="columns"):
        render._full_qpos(robot, np.zeros((1, 4)))
