"""Contact slots: the deepest `box_contacts` corners of each box get rows (naive loop as the
reference), every candidate of capsules and spheres."""

import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.body.models import get_body_model
from physcap_jax.sim.model import SolverOptions, build_model
from physcap_jax.sim.rows import contact_slots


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
