"""PCA pose spaces (thesis 5.4.1.2) against an independent eigen-decomposition."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.mocap.pca import (
    fit_pca,
    full_pose,
    identity_space,
    load_space,
    pose_angles,
    save_space,
)


def _training_angles(n=400, d=12, latent=3, seed=0):
    """Angles driven by a few latent factors plus noise, some wrapping through +-pi."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, latent))
    a = z @ rng.normal(scale=0.25, size=(latent, d)) + rng.normal(scale=0.02, size=(n, d))
    a[:, 0] += np.pi  # straddles the wrap-around: raw-angle PCA would fail here
    return np.arctan2(np.sin(a), np.cos(a))


@pytest.fixture(scope="module")
def data():
    a = _training_angles()
    return a, fit_pca(a, name="walk")


def _features(a):
    return np.stack([np.sin(a), np.cos(a)], -1).reshape(a.shape[0], -1)


def test_variance_and_components_match_eigh(data):
    a, sp = data
    f = _features(a)
    cov = np.cov(f, rowvar=False)  # independent: covariance eigen-decomposition
    w, v = np.linalg.eigh(cov)
    w, v = w[::-1], v[:, ::-1]
    ratio = w / w.sum()
    k = sp.dim
    assert np.sum(ratio[:k]) >= 0.95
    assert np.sum(ratio[: k - 1]) < 0.95  # the smallest such k
    assert 2 <= k <= 8  # a 3-factor model needs few components
    np.testing.assert_allclose(np.asarray(sp.explained), ratio[:k], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(np.asarray(sp.sigma), np.sqrt(w[:k]), rtol=1e-4)
    # same subspace: projectors agree
    u = np.asarray(sp.basis, float)
    np.testing.assert_allclose(u @ u.T, v[:, :k] @ v[:, :k].T, atol=1e-4)
    np.testing.assert_allclose(np.asarray(sp.hi), 4 * np.sqrt(w[:k]), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(sp.lo), -np.asarray(sp.hi))


def test_reconstruction_within_discarded_variance(data):
    a, sp = data
    f = _features(a)
    t = sp.project(jnp.asarray(a, jnp.float32))
    f_rec = np.asarray(t @ sp.basis.T + sp.mean, float)
    # the squared feature residual summed over the training set is exactly the discarded
    # variance times (N - 1)
    cov_w = np.linalg.eigvalsh(np.cov(f, rowvar=False))[::-1]
    resid = np.sum((f - f_rec) ** 2)
    np.testing.assert_allclose(resid, (a.shape[0] - 1) * cov_w[sp.dim:].sum(), rtol=2e-3)
    # angle error per joint bounded by the (sin, cos) residual: |da| <= arcsin(e), e < 1
    a_rec = np.asarray(sp.reconstruct(t), float)
    e = np.linalg.norm((f - f_rec).reshape(a.shape + (2,)), axis=-1)
    da = np.abs(np.angle(np.exp(1j * (a_rec - a))))
    assert np.all(e < 1)
    assert np.all(da <= np.arcsin(e) + 1e-4)
    assert np.mean(da) < 0.05  # and small on the training poses
    # the coefficients of the training poses are centred; per component at most 1/16 lie
    # outside +-4 sigma (Chebyshev), and the box is their +-4 sigma
    tn = np.asarray(t)
    out = np.mean((tn < np.asarray(sp.lo)) | (tn > np.asarray(sp.hi)), 0)
    assert np.all(out <= 1 / 16) and np.mean(np.asarray(sp.in_box(t))) > 0.9
    np.testing.assert_allclose(np.asarray(t).mean(0), 0.0, atol=1e-4)


def test_sin_cos_handles_wraparound(data):
    a, sp = data
    # the first angle straddles +-pi; its reconstruction must not be pulled towards 0
    a_rec = np.asarray(sp.reconstruct(sp.project(jnp.asarray(a, jnp.float32))))
    err = np.abs(np.angle(np.exp(1j * (a_rec[:, 0] - a[:, 0]))))
    assert np.median(err) < 0.05
    assert np.all(np.abs(a_rec[:, 0]) > 1.5)


def test_identity_space_exact():
    lim = np.tile([-2.0, 2.0], (7, 1))
    sp = identity_space(7, lim)
    a = jnp.asarray(np.random.default_rng(1).uniform(-2, 2, (5, 7)), jnp.float32)
    assert sp.dim == 7
    np.testing.assert_array_equal(np.asarray(sp.project(a)), np.asarray(a))
    np.testing.assert_array_equal(np.asarray(sp.reconstruct(a)), np.asarray(a))
    assert bool(jnp.all(sp.in_box(a)))
    assert not bool(sp.in_box(jnp.full(7, 2.5)))
    np.testing.assert_array_equal(np.asarray(sp.clip_box(jnp.full(7, 2.5))), 2.0)


def test_save_load_round_trip(tmp_path, data):
    a, sp = data
    for space in (sp, identity_space(5)):
        path = tmp_path / f"{space.kind}.npz"
        save_space(path, space)
        back = load_space(path)
        assert (back.kind, back.name, back.root, back.dim) == (space.kind, space.name,
                                                              space.root, space.dim)
        for k in ("basis", "mean", "sigma", "lo", "hi", "explained"):
            np.testing.assert_array_equal(np.asarray(getattr(back, k)),
                                          np.asarray(getattr(space, k)))
    bad = tmp_path / "bad.npz"
    np.savez(bad, format="physcap-posespace/1", kind="pca")
    with pytest.raises(ValueError, match="basis"):
        load_space(bad)


def test_jit_vmap_grad(data):
    a, sp = data
    x = jnp.asarray(a[:16], jnp.float32)
    t_jit = jax.jit(lambda s, y: s.project(y))(sp, x)
    t_vmap = jax.vmap(sp.project)(x)
    np.testing.assert_allclose(np.asarray(t_jit), np.asarray(t_vmap), atol=1e-5)
    g = jax.grad(lambda t: jnp.sum(jnp.sin(sp.reconstruct(t))))(t_jit[0])
    assert g.shape == (sp.dim,) and bool(jnp.all(jnp.isfinite(g)))


def test_pose_angles_and_full_pose():
    q = np.arange(2 * 43, dtype=float).reshape(2, 43)
    for root, k in (("all", 3), ("pitch_roll", 4), ("none", 6)):
        ang = pose_angles(q, root)
        assert ang.shape == (2, 43 - k)
        np.testing.assert_array_equal(np.asarray(full_pose(ang, q, root)), q)
    with pytest.raises(ValueError):
        pose_angles(q, "heading")
    with pytest.raises(ValueError):
        fit_pca(np.zeros((1, 3)))
