"""Contact slots: the deepest `box_contacts` corners of each box get rows (naive loop as the
reference), every candidate of capsules and spheres."""

import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.body.models import get_body_model
from physcap_jax.sim.model import SolverOptions, build_model
from physcap_jax.sim.rows import INF, contact_slots


@pytest.mark.parametrize("keep", [1, 4, 8])
def test_contact_slots_are_the_deepest_corners_in_corner_order(keep):
    model, _ = build_model(get_body_model("vondrak18"), options=SolverOptions(box_contacts=keep))
    t = model.topo
    for seed in range(3):
        d = np.random.default_rng(seed).normal(size=t.ncand)
        ref = []
        for cand, k in t.cp_groups:
            cand = np.asarray(cand)
            deepest = sorted(range(len(cand)), key=lambda i: d[cand[i]])[:k]
            ref += [int(cand[i]) for i in sorted(deepest)]
        got = np.asarray(contact_slots(t, jnp.asarray(d)))
        np.testing.assert_array_equal(got, ref)
        assert len(got) == t.ncp == len(t.slot_body)
        np.testing.assert_array_equal(np.asarray(t.cp_body)[got], t.slot_body)


def _skip_run(drifting_stand, skip):
    """Checks the contact rows of a drifting stand at contact_skip = skip; returns its
    start and its state after 120 steps."""
    import jax

    from physcap_jax.sim.compile import jit
    from physcap_jax.sim.step import _pre_solve, step

    model, s, ctrl = drifting_stand(SolverOptions(contact_skip=skip))
    t = model.topo
    _, _, rows, _, (con, vn), _ = jit(lambda s: _pre_solve(model, s, ctrl))(s)
    c0, n = t.contact_row_start, t.ncp
    hi, mu = np.asarray(rows.hi)[c0::3][:n], np.asarray(rows.mu)[c0 + 1::3][:n]
    dist, vn = np.asarray(con.dist), np.asarray(vn)
    far = dist > skip + float(model.dt) * np.maximum(-vn, 0.0)
    assert (far.sum() > n // 2) if skip < 1 else not far.any()
    assert np.all(hi[far] == 0) and np.all(mu[far] == 0)
    assert np.all(hi[~far] == INF) and np.all(mu[~far] > 0)

    def body(c, _):
        return step(model, c, ctrl)[0], None

    return s, jit(lambda s: jax.lax.scan(body, s, None, length=120)[0])(s)


def test_contact_skip_pins_the_far_slots_and_keeps_a_standing_motion(drifting_stand):
    """SolverOptions.contact_skip: the slots farther than the margin plus their approach
    within the step, without a warm start, get bounds [0, 0] and friction 0; the others
    keep [0, inf) and their friction. A drifting, spinning stand (feet on the ground,
    everything else far) then moves to the same bits for 120 steps as with every slot
    free (inf, the default). (The kernel skipping pinned rows: tests/test_sim_native.py.)"""
    import jax

    s, a = _skip_run(drifting_stand, float("inf"))
    _, b = _skip_run(drifting_stand, 0.05)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert float(np.abs(np.asarray(a.xpos) - np.asarray(s.xpos)).max()) > 0.02  # it moved
