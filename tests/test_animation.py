"""The arm animation: the GIF is written with the expected frames, and what each frame draws is
the forward kinematics of the trajectory's sample (checked on the artists, not on pixels), on
random arms and random joint paths."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

import scarajax as sj
from scarajax.animation import _blitted_frames, _drawing, animate, arm_animation, frame_samples

# Animations built to inspect their artists are never saved; matplotlib warns when they are freed.
pytestmark = pytest.mark.filterwarnings("ignore:Animation was deleted")

# The artists hold float64 copies of the kinematics; only rounding separates them.
_TOLERANCE = 1e-12


def _run(key, n=61, t1=1.5, *, target=True):
    """A trajectory of a random joint path (no simulation: the drawing is what is tested)."""
    k1, k2 = jax.random.split(key)
    t = jnp.linspace(0.0, t1, n)
    c = jax.random.normal(k1, (3, 2))
    q = c[0] + c[1] * jnp.sin(2.0 * t)[:, None] + c[2] * t[:, None] ** 2
    qd_target = q + 0.05 * jax.random.normal(k2, q.shape)
    z = jnp.zeros((n, 2))
    return sj.Trajectory(
        t=t,
        q=q,
        qd=z,
        tau=z,
        z=jnp.zeros((n, 0)),
        info={},
        diverged=jnp.asarray(False),
        solver_ok=jnp.asarray(True),
        target=sj.Target(q=qd_target) if target else sj.Target(),
    )


@pytest.mark.parametrize("seed", range(3))
def test_frames_draw_the_forward_kinematics(seed):
    key = jax.random.key(seed)
    p = sj.random_arm(jax.random.fold_in(key, 1))
    tr = _run(key)
    a = arm_animation(tr, p, fps=10.0)
    assert a.frames[0] == 0 and a.frames[-1] == tr.t.size - 1
    for i in range(len(a.frames)):
        a.update(i)
        k = int(a.frames[i])
        x, y = a.links.get_data()
        tip = np.asarray(sj.forward_kinematics(p, tr.q[k]))
        elbow = np.array([float(p.l1 * jnp.cos(tr.q[k, 0])), float(p.l1 * jnp.sin(tr.q[k, 0]))])
        np.testing.assert_allclose([x[-1], y[-1]], tip, atol=_TOLERANCE)  # the link end: the tip
        np.testing.assert_allclose([x[1], y[1]], elbow, atol=_TOLERANCE)
        np.testing.assert_allclose([x[0], y[0]], [0.0, 0.0], atol=_TOLERANCE)
        px, py = a.tip_path.get_data()
        assert len(px) == k + 1  # the path so far
        np.testing.assert_allclose([px[-1], py[-1]], tip, atol=_TOLERANCE)
        dx, dy = a.desired.get_data()
        np.testing.assert_allclose([dx[0], dy[0]], sj.forward_kinematics(p, tr.target.q[k]), atol=_TOLERANCE)
    tx, ty = a.target.get_data()
    np.testing.assert_allclose([tx[0], ty[0]], sj.forward_kinematics(p, tr.target.q[-1]), atol=_TOLERANCE)


def test_a_tip_target_is_drawn_as_given():
    key = jax.random.key(11)
    p = sj.random_arm(key)
    tr = _run(key, target=False)
    tip_target = jax.vmap(lambda q: sj.forward_kinematics(p, q))(tr.q + 0.1)
    a = arm_animation(tr.__class__(**{**vars(tr), "target": sj.Target(p=tip_target)}), p, fps=5.0)
    for i in range(len(a.frames)):
        a.update(i)
        dx, dy = a.desired.get_data()
        np.testing.assert_allclose([dx[0], dy[0]], tip_target[a.frames[i]], atol=_TOLERANCE)
    np.testing.assert_allclose(np.ravel(a.target.get_data()), tip_target[-1], atol=_TOLERANCE)


def test_frame_samples():
    t = np.linspace(0.0, 1.0, 501)  # 2 ms samples
    idx = frame_samples(t, 20.0)
    assert idx.size == 21 and idx[-1] == 500
    np.testing.assert_allclose(t[idx], np.linspace(0.0, 1.0, 21), atol=1e-12)  # every 50 ms, on the samples
    assert frame_samples(t, 20.0, max_frames=5).size == 5
    assert frame_samples(t, 1e6).size == 501  # never more frames than samples
    for bad in (0.0, -1.0, float("nan"), "20", True):
        with pytest.raises(ValueError, match=r"fps must be a positive number \(frames per second\); got"):
            frame_samples(t, bad)


def test_gif_written_with_the_frames(tmp_path):
    key = jax.random.key(7)
    p = sj.random_arm(key)
    tr = _run(key, target=False)  # a run that tracks nothing: no target drawn
    path = animate(tr, p, tmp_path / "arm.gif", fps=12.0, title="random arm", size=2.5, dpi=50)
    expected = frame_samples(np.asarray(tr.t), 12.0).size
    with Image.open(path) as im:
        assert im.format == "GIF" and im.n_frames == expected
    assert not list(tmp_path.glob(".arm.gif.*"))  # no temporary file left


@pytest.mark.parametrize("seed", range(2))
def test_gif_frames_are_the_pixels_of_a_full_draw(seed):
    """The GIF's frames are drawn by blitting (the still parts once): each must be, pixel for
    pixel, what a full draw of the animation's figure at that frame shows, laid out once, on
    random arms and paths, with a joint target (seed 0) and with none (seed 1)."""
    key = jax.random.key(100 + seed)
    p = sj.random_arm(jax.random.fold_in(key, 1))
    tr = _run(key, target=seed == 0)
    frames = list(_blitted_frames(_drawing(tr, p, 12.0, None, "a title", 3.0), 60.0))
    a = arm_animation(tr, p, fps=12.0, title="a title", size=3.0)
    a.figure.set_dpi(60.0)
    a.figure.canvas.draw()  # the animation's first draw (it draws its first frame after it)
    a.figure.set_layout_engine("none")  # the GIF is laid out once (no frame-to-frame jitter)
    assert len(frames) == len(a.frames) > 5
    for i in (0, 1, len(frames) // 2, len(frames) - 1):
        a.update(i)
        a.figure.canvas.draw()
        full = np.asarray(a.figure.canvas.buffer_rgba())
        assert frames[i].shape == full.shape == (180, 180, 4)
        np.testing.assert_array_equal(frames[i], full)
    assert not np.array_equal(frames[0], frames[-1])  # the frames move


def test_bad_arguments_are_named(tmp_path):
    tr = _run(jax.random.key(0))
    p = sj.default_arm()
    with pytest.raises(ValueError, match=r"\.gif"):
        animate(tr, p, tmp_path / "arm.png")
    with pytest.raises(ValueError, match="plant must be an ArmParams"):
        arm_animation(tr, sj.base_parameters(p))
    with pytest.raises(ValueError, match="one run"):
        arm_animation(tr.__class__(**{**vars(tr), "q": jnp.stack([tr.q, tr.q])}), p)


@pytest.mark.slow  # a compiled command-line run
def test_simulate_animate(tmp_path):
    from scarajax.cli import main

    gif, out = tmp_path / "arm.gif", tmp_path / "s.json"
    assert main(["simulate", "--quick", "--animate", str(gif), "--out", str(out), "--quiet"]) == 0
    with Image.open(gif) as im:
        assert im.n_frames == 11  # 0.5 s at 20 frames per second, both ends
    assert main(["simulate", "--quick", "--animate", str(tmp_path / "arm.png")]) == 2  # not a GIF
    bad = tmp_path / "notes.gif"
    bad.write_text("my notes")
    assert main(["simulate", "--quick", "--animate", str(bad)]) == 2  # not a GIF: never overwritten
    assert bad.read_text() == "my notes"
