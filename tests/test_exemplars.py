"""Exemplar database (thesis 4.2.2.1): batched query vs a naive loop, invariances, sampling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.mocap.exemplars import (
    build_database,
    load_database,
    predict,
    query,
    sample,
    save_database,
    training_pairs,
)
from physcap_jax.mocap.retarget import pose_velocity

NDOF = 19  # a small pose vector: root (6) + 13 joint angles


def _clip(seed, T=150, fps=30.0):
    rng = np.random.default_rng(seed)
    t = np.arange(T) / fps
    q = np.zeros((T, NDOF))
    f = rng.uniform(0.3, 1.2, NDOF)
    ph = rng.uniform(0, 2 * np.pi, NDOF)
    amp = rng.uniform(0.1, 0.8, NDOF)
    q[:] = amp * np.sin(2 * np.pi * f * t[:, None] + ph)
    q[:, 0] = 1.2 * t * np.cos(0.4 * t)  # walks along a curve
    q[:, 1] = 1.2 * t * np.sin(0.4 * t)
    q[:, 2] = 0.95 + 0.03 * np.sin(4 * t)
    q[:, 3] = 0.4 * t + seed  # heading turns
    return q, pose_velocity(q, fps)


@pytest.fixture(scope="module")
def db_and_clips():
    clips = [_clip(s) for s in range(4)]
    return build_database(clips), clips


def _transform(q, qdot, theta, shift):
    """The same motion rotated by theta about z and shifted by `shift` (world)."""
    c, s = np.cos(theta), np.sin(theta)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    q2, qd2 = q.copy(), qdot.copy()
    q2[:, 0:3] = q[:, 0:3] @ rz.T + shift
    q2[:, 3] = q[:, 3] + theta
    qd2[:, 0:3] = qdot[:, 0:3] @ rz.T
    qd2[:, 3:6] = qdot[:, 3:6] @ rz.T
    return q2, qd2


def _naive_features(q, qdot):
    """Independent numpy version: drop x, y, z, yaw; rotate root velocities by -yaw."""
    out_p, out_v = [], []
    for qi, vi in zip(q, qdot):
        c, s = np.cos(qi[3]), np.sin(qi[3])
        rinv = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]])
        out_p.append(qi[4:])
        out_v.append(np.concatenate([rinv @ vi[0:3], rinv @ vi[3:6], vi[6:]]))
    return np.array(out_p), np.array(out_v)


def test_query_equals_naive_loop(db_and_clips):
    db, clips = db_and_clips
    pose = np.concatenate([_naive_features(q[:-1], qd[:-1])[0] for q, qd in clips])
    vel = np.concatenate([_naive_features(q[:-1], qd[:-1])[1] for q, qd in clips])
    reg = 0.1
    cp = np.cov(pose, rowvar=False)
    cp += reg * np.trace(cp) / cp.shape[0] * np.eye(cp.shape[0])
    cv = np.cov(vel, rowvar=False)
    cv += reg * np.trace(cv) / cv.shape[0] * np.eye(cv.shape[0])
    ip, iv = np.linalg.inv(cp), np.linalg.inv(cv)
    rng = np.random.default_rng(7)
    qq, qqd = _clip(11, T=40)
    qq = qq + rng.normal(scale=0.05, size=qq.shape)
    k = 6
    idx, dist, wgt = query(db, jnp.asarray(qq, jnp.float32), jnp.asarray(qqd, jnp.float32), k=k,
                           chunk=97)  # chunk not dividing N: exercises the overlap merge
    fp, fv = _naive_features(qq, qqd)
    sigma = float(db.sigma)
    for i in range(len(qq)):
        dp = np.sqrt(np.einsum("nd,de,ne->n", pose - fp[i], ip, pose - fp[i]))
        dv = np.sqrt(np.einsum("nd,de,ne->n", vel - fv[i], iv, vel - fv[i]))
        d = 0.9 * dp + 0.1 * dv
        order = np.argsort(d)[:k]
        np.testing.assert_array_equal(np.asarray(idx[i]), order)
        np.testing.assert_allclose(np.asarray(dist[i]), d[order], rtol=2e-3, atol=2e-3)
        kern = np.exp(-d[order] ** 2 / (2 * sigma ** 2))
        np.testing.assert_allclose(np.asarray(wgt[i]), kern / kern.sum(), rtol=1e-2, atol=1e-4)
    # a single chunk gives the same neighbours
    idx1, dist1, _ = query(db, jnp.asarray(qq, jnp.float32), jnp.asarray(qqd, jnp.float32), k=k)
    np.testing.assert_array_equal(np.asarray(idx1), np.asarray(idx))


def test_heading_and_position_invariance(db_and_clips):
    db, clips = db_and_clips
    q, qd = _clip(21, T=30)
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    idx0, d0, w0 = query(db, f32(q), f32(qd), k=5)
    q2, qd2 = _transform(q, qd, 1.3, np.array([4.0, -2.5, 0.0]))
    idx1, d1, w1 = query(db, f32(q2), f32(qd2), k=5)
    np.testing.assert_array_equal(np.asarray(idx0), np.asarray(idx1))
    np.testing.assert_allclose(np.asarray(d0), np.asarray(d1), rtol=1e-4, atol=1e-4)
    # the prediction moves with the query
    p0 = np.asarray(predict(db, f32(q), f32(qd), k=5))
    p1 = np.asarray(predict(db, f32(q2), f32(qd2), k=5))
    p0t, _ = _transform(p0, np.zeros_like(p0), 1.3, np.array([4.0, -2.5, 0.0]))
    np.testing.assert_allclose(p1, p0t, atol=2e-4)
    # a database of the rotated/shifted clips answers identically
    db2 = build_database([_transform(a, b, -0.7, np.array([1.0, 2.0, 0.0])) for a, b in clips])
    idx2, d2, _ = query(db2, f32(q), f32(qd), k=5)
    np.testing.assert_array_equal(np.asarray(idx0), np.asarray(idx2))
    np.testing.assert_allclose(np.asarray(d0), np.asarray(d2), rtol=1e-3, atol=1e-3)


def test_training_frame_finds_itself_and_predicts_its_successor(db_and_clips):
    db, clips = db_and_clips
    q, qd = clips[2]
    t = 50
    n_before = sum(len(c[0]) - 1 for c in clips[:2])
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    idx, dist, _ = query(db, f32(q[t:t + 1]), f32(qd[t:t + 1]), k=1)
    assert int(idx[0, 0]) == n_before + t and float(dist[0, 0]) < 1e-2
    pred = np.asarray(predict(db, f32(q[t:t + 1]), f32(qd[t:t + 1]), k=1))[0]
    np.testing.assert_allclose(pred, q[t + 1], atol=1e-4)
    # delta mode: the neighbour's change added to the query's pose
    off = q[t:t + 1].copy()
    off[:, 8] += 0.01
    pd = np.asarray(predict(db, f32(off), f32(qd[t:t + 1]), k=1, mode="delta"))[0]
    idx1, _, _ = query(db, f32(off), f32(qd[t:t + 1]), k=1)
    j = int(idx1[0, 0])
    want = off[0, 4:] + np.asarray(db.out)[j, 4:] - np.asarray(db.cur)[j]
    np.testing.assert_allclose(pd[4:], want, atol=1e-4)


def test_accel_mode_is_the_exemplars_departure_from_constant_velocity(db_and_clips):
    """mode="accel": at a training frame it predicts the successor (the query's own
    velocity carried one frame plus the exemplar's residual); a faster query keeps its
    extra velocity (q_{t+1} + dt x the difference); it moves with the query's heading."""
    db, clips = db_and_clips
    q, qd = clips[1]
    t, fps = 40, 30.0
    n_before = len(clips[0][0]) - 1
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    run = lambda a, b: np.asarray(predict(db, f32(a), f32(b), k=1, mode="accel", fps=fps))
    np.testing.assert_allclose(run(q[t:t + 1], qd[t:t + 1])[0], q[t + 1], atol=2e-4)
    fast = qd[t:t + 1].copy()
    fast[:, 8] += 0.3
    idx, _, _ = query(db, f32(q[t:t + 1]), f32(fast), k=1)
    assert int(idx[0, 0]) == n_before + t  # the same neighbour
    want = q[t + 1].copy()
    want[8] += 0.3 / fps
    np.testing.assert_allclose(run(q[t:t + 1], fast)[0], want, atol=2e-4)
    q2, qd2 = _transform(q[t:t + 1], qd[t:t + 1], 0.8, np.array([-3.0, 1.0, 0.0]))
    p2 = run(q2, qd2)
    want2, _ = _transform(q[t + 1:t + 2], qd[t + 1:t + 2], 0.8, np.array([-3.0, 1.0, 0.0]))
    np.testing.assert_allclose(p2, want2, atol=5e-4)
    with pytest.raises(ValueError, match="fps"):
        predict(db, f32(q[t:t + 1]), f32(qd[t:t + 1]), mode="accel")
    with pytest.raises(ValueError, match="mode"):
        predict(db, f32(q[t:t + 1]), f32(qd[t:t + 1]), mode="jerk")


def test_sampling_reproduces_neighbours_successors(db_and_clips):
    db, _ = db_and_clips
    q, qd = _clip(5, T=3)
    n = 4000
    qq = jnp.asarray(np.repeat(q[1:2], n, 0), jnp.float32)
    qqd = jnp.asarray(np.repeat(qd[1:2], n, 0), jnp.float32)
    out, pick = sample(db, jax.random.PRNGKey(0), qq, qqd, k=4, world=False)
    idx, _, wgt = query(db, qq[:1], qqd[:1], k=4)
    idx, wgt = np.asarray(idx[0]), np.asarray(wgt[0])
    pick = np.asarray(pick)
    assert set(np.unique(pick)) <= set(idx)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(db.out)[pick])
    freq = np.array([np.mean(pick == i) for i in idx])
    assert np.all(np.abs(freq - wgt) < 4 * np.sqrt(wgt * (1 - wgt) / n) + 1e-3)
    # kernel regression is the weight-average of the same successors
    mean = np.asarray(predict(db, qq[:1], qqd[:1], k=4, world=False))[0]
    np.testing.assert_allclose(mean, wgt @ np.asarray(db.out)[idx], atol=1e-5)


def test_save_load_and_bad_input(tmp_path, db_and_clips):
    db, _ = db_and_clips
    save_database(tmp_path / "db.npz", db)
    back = load_database(tmp_path / "db.npz")
    for name in ("zp", "zv", "out", "chol_p", "sigma", "w"):
        np.testing.assert_array_equal(np.asarray(getattr(back, name)),
                                      np.asarray(getattr(db, name)))
    with pytest.raises(ValueError):
        training_pairs(np.zeros((1, NDOF)), np.zeros((1, NDOF)))
    with pytest.raises(FileNotFoundError):
        load_database(tmp_path / "missing.npz")
    q, qd = _clip(0, T=5)
    with pytest.raises(ValueError, match="frame rates"):
        build_database([{"q": q, "qdot": qd, "fps": 30.0}, {"q": q, "qdot": qd, "fps": 120.0}])
