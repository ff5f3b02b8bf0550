"""scripts/profile_step.py: the launch count of an optimised HLO module (a naive count of
a module written out by hand as the reference), and one small profile run."""

import importlib.util
import os

import pytest

_HLO = """HloModule m

%fused_computation (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  %a = f32[4]{0} add(%p, %p)
  ROOT %m = f32[4]{0} multiply(%a, %a)
}

%body (c: (s32[], f32[4])) -> (s32[], f32[4]) {
  %c = (s32[], f32[4]{0}) parameter(0)
  %i = s32[] get-tuple-element(%c), index=0
  %x = f32[4]{0} get-tuple-element(%c), index=1
  %one = s32[] constant(1)
  %j = s32[] add(%i, %one)
  %f = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused_computation
  %k = (f32[4]{0}, f32[4]{0}) custom-call(%f), custom_call_target="t"
  %y = f32[4]{0} get-tuple-element(%k), index=0
  %z = f32[4]{0} copy(%y)
  ROOT %t = (s32[], f32[4]{0}) tuple(%j, %z)
}

ENTRY %main (x: f32[4]) -> f32[4] {
  %x = f32[4]{0} parameter(0)
  ROOT %n = f32[4]{0} negate(%x)
}
"""


def _script():
    spec = importlib.util.spec_from_file_location(
        "profile_step", os.path.join(os.path.dirname(__file__), "..", "scripts",
                                     "profile_step.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_launches_count_the_loop_body_outside_fusions():
    """The body launches add, fusion, custom-call and copy (parameters, constants,
    tuples and their elements left out; the fused computation's own add and multiply are
    one launch, the fusion); the entry launches one."""
    got = _script().count_launches(_HLO)
    assert got == {"largest": 4, "custom_calls": 1}


@pytest.mark.slow
def test_a_profile_run_reports_every_part():
    r = _script().profile("passive_fall", batch=1, nsteps=5, settle=2, min_time=0.01,
                          solvers=({}, {"contact_skip": 0.05}), rounds=1)
    assert [v["solver"] for v in r["variants"]] == [{}, {"contact_skip": 0.05}]
    for v in r["variants"]:
        assert set(v["steps_per_s"]) == {"step", "pre_solve", "solve_native", "post_solve",
                                         "solve_pure_jax"}
        assert all(x > 0 for x in v["steps_per_s"].values())
    assert r["launches_step"]["largest"] > r["launches_pre_solve"]["largest"] > 0
    assert r["launches_step"]["custom_calls"] >= 1
