"""Root-orientation rows (thesis eq. 5.7, `SolverOptions(root_motor=True)`) and the
inverse-dynamics query `solve_impulses`: the error decays by (1 - alpha) per step as the
row's stabilisation asks, the rows are inert when off, their bound is gamma m_root, the
query returns the impulses the step applies, and a passive world's rows are unchanged."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.math.rotations import quat_to_rotvec
from physcap_jax.sim.model import SolverOptions, replace
from physcap_jax.sim.setup import standing_world
from physcap_jax.sim.step import solve_impulses, step

ANGLE = 0.3  # rad about world x


@pytest.fixture(scope="module")
def floating():
    """vondrak18 held in its rest pose, 1 m above the ground, no gravity (no contacts,
    nothing but the joints, the motors and the root rows act)."""
    w = standing_world(options=SolverOptions(root_motor=True))
    m = replace(w.model, gravity=jnp.zeros(3))
    s = replace(w.state, xpos=w.state.xpos + jnp.array([0.0, 0.0, 1.0]))
    qt = jnp.array([np.cos(ANGLE / 2), np.sin(ANGLE / 2), 0.0, 0.0], jnp.float32)
    ctrl = replace(w.ctrl, root_target=qt, root_alpha=jnp.float32(0.2),
                   root_softness=jnp.float32(0.0), root_active=jnp.float32(1.0))
    return m, s, ctrl, jax.jit(step), jax.jit(solve_impulses)


def _root_angle(state):
    return np.asarray(quat_to_rotvec(state.xquat[0]))


def test_layout(floating):
    m = floating[0]
    t = m.topo
    assert t.root_row_start == t.nrows - 3
    plain = standing_world().model.topo
    assert plain.root_row_start == -1
    assert t.nrows == plain.nrows + 3
    assert t.contact_row_start == plain.contact_row_start


def test_error_decays_as_alpha_asks(floating):
    m, s, ctrl, f, _ = floating
    # unbounded in effect: turning the whole 75 kg body needs more than gamma m_root
    ctrl = replace(ctrl, gamma=jnp.float32(1e5))
    errs = []
    for _ in range(12):
        s, _ = f(m, s, ctrl)
        errs.append(ANGLE - _root_angle(s)[0])
    errs = np.array(errs)
    # each step removes the fraction alpha = 0.2 of the error (exponential decay, 3.2.4.1)
    ratios = errs[1:] / errs[:-1]
    np.testing.assert_allclose(ratios, 0.8, atol=0.02)
    assert abs(errs[0] - 0.8 * ANGLE) < 0.01
    for _ in range(48):
        s, _ = f(m, s, ctrl)
    np.testing.assert_allclose(_root_angle(s), [ANGLE, 0.0, 0.0], atol=1e-4)


def test_off_rows_do_nothing(floating):
    m, s, ctrl, f, q = floating
    off = replace(ctrl, root_active=jnp.float32(0.0))
    lam = q(m, s, off)
    np.testing.assert_array_equal(np.asarray(lam[m.topo.root_row_start:]), 0.0)
    s2, _ = f(m, s, off)
    np.testing.assert_allclose(_root_angle(s2), 0.0, atol=1e-5)


def test_bound_is_gamma_m_root(floating):
    m, s, ctrl, _, q = floating
    weak = replace(ctrl, gamma=jnp.float32(1.0), root_alpha=jnp.float32(1.0))
    lam = np.asarray(q(m, s, weak))[m.topo.root_row_start:]
    bound = 1.0 * float(m.body_mass[0]) * float(m.dt)
    assert abs(lam[0]) == pytest.approx(bound, rel=1e-5)  # saturated about x
    assert np.all(np.abs(lam) <= bound * (1 + 1e-5))


def test_query_equals_step_impulses(floating):
    m, s, ctrl, f, q = floating
    s2, _ = f(m, s, ctrl)
    np.testing.assert_allclose(np.asarray(q(m, s, ctrl)), np.asarray(s2.lam), rtol=1e-5,
                               atol=1e-7)
    # the root rows' angular impulse is what turns the pelvis: it points along +x
    lam = np.asarray(s2.lam[m.topo.root_row_start:])
    assert lam[0] > 0 and abs(lam[1]) < 0.05 * lam[0] and abs(lam[2]) < 0.05 * lam[0]
