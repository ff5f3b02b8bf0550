"""The compiled CPU kernel of the PGS sweeps (physcap_jax.sim.native) inside whole steps:
built, the same simulation as the pure-JAX sweeps, a world's result independent of its
batch, vmap of a single-world step one kernel call, and a switch that turns it off.
(The kernel against the reference sweeps, row by row: tests/test_sim_grad.py,
test_compact_sweeps_equal_the_forward_sweeps.)"""

import os
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physcap_jax.sim import native
from physcap_jax.sim.compile import jit
from physcap_jax.sim.model import SolverOptions
from physcap_jax.sim.step import step, step_batch


def test_the_kernel_is_built_and_loads():
    assert native.library_path() is not None, "physcap_jax/sim/_native/_pgs*.so missing"
    assert native.available()


@pytest.fixture(scope="module")
def worlds(drifting_stand):
    """(native, pure-JAX) (model, states (B,...), ctrl) of 5 drifting standing worlds,
    each pushed sideways at its own speed, and (model, state, ctrl) of one with split
    impulse."""
    out = []
    b = 5
    push = jnp.linspace(-0.4, 0.4, b)[:, None]
    for nat in (True, False):
        model, s, ctrl = drifting_stand(SolverOptions(native=nat))
        states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (5,) + x.shape), s)
        states = states.__class__(states.xpos, states.xquat, states.vel.at[:, :, 0].add(push),
                                  states.angvel, states.time, states.lam)
        out.append((model, states, ctrl))
    out.append(drifting_stand(SolverOptions(split_impulse=True)))
    return out


def _steps(model, states, ctrl, n):
    """n steps of `step_batch` (one compiled step, called n times)."""
    one = jit(lambda s: step_batch(model, s, ctrl, ctrl_axes=None))
    for _ in range(n):
        states, info = one(states)
    return states, info


def test_kernel_steps_match_the_pure_jax_steps(worlds):
    """Ten steps of five worlds (contacts with friction, joints, limits, motors) with the
    kernel and with the pure-JAX sweeps: the same motion to float32 round-off."""
    (m1, s1, c1), (m0, s0, c0) = worlds[:2]
    a, ia = _steps(m1, s1, c1, 10)
    b, ib = _steps(m0, s0, c0, 10)
    np.testing.assert_allclose(np.asarray(a.xpos), np.asarray(b.xpos), atol=1e-4)
    np.testing.assert_allclose(np.asarray(a.vel), np.asarray(b.vel), atol=2e-3)
    assert np.abs(np.asarray(a.vel) - np.asarray(s1.vel)).max() > 0.05  # it moved
    np.testing.assert_allclose(np.asarray(ia.residual_max), np.asarray(ib.residual_max),
                               rtol=0.2, atol=1e-3)


@pytest.fixture(scope="module")
def solve_args(worlds):
    """The arguments of `solver.solve` for the first step of 11 drifting standing worlds
    (batch-last, as `step_batch` solves), with split impulse: (topo, args)."""
    from physcap_jax.sim import step as sim_step

    model, s, ctrl = worlds[2]
    b = 11
    states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), s)
    states = states.__class__(states.xpos, states.xquat,
                              states.vel.at[:, :, 1].add(jnp.linspace(-1, 1, b)[:, None]),
                              states.angvel, states.time, states.lam)
    last = lambda x: jnp.moveaxis(x, 0, -1)

    def arrays(states):
        pre = jax.vmap(sim_step._pre_solve, in_axes=(None, 0, None))
        v, iinv, rows, lam0, _, (minv, omega, beta) = pre(model, states, ctrl)
        return (jax.tree_util.tree_map(last, rows), last(v), last(minv), last(iinv),
                last(lam0), omega, beta)

    return model.topo, jit(arrays)(states)


def test_kernel_solve_matches_the_pure_jax_solve(solve_args):
    """The kernel's solve (set-up, 16 sweeps with momentum, split-impulse pseudo rows,
    residual) against the pure-JAX solve on the same rows: equal to float32 round-off."""
    from physcap_jax.sim import solver

    topo, args = solve_args
    got = jit(lambda a: solver._solve_native(topo, *a))(args)
    ref = jit(lambda a: solver._solve_jax(topo, *a))(args)
    for name, a, b in zip(("v", "p", "lam", "rmax", "rrms"), ref, got):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape, name
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5 * (np.abs(a).max() + 1e-3),
                                   err_msg=name)
    assert np.abs(np.asarray(ref[1])).max() > 0  # the pseudo rows did something
    assert np.abs(np.asarray(ref[2])).max() > 0


def test_a_world_gives_the_same_bits_alone_and_in_a_batch(solve_args):
    """The kernel packs worlds into tiles and vectorises over them: world 9 of a batch of
    11 (in the second, padded tile) and world 9 solved alone (a batch of one) give
    identical bits."""
    from physcap_jax.sim import solver

    topo, args = solve_args
    run = jit(lambda a: solver._solve_native(topo, *a))
    a = run(args)
    b = run(jax.tree_util.tree_map(lambda x: x[..., 9:10], args))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x)[..., 9], np.asarray(y)[..., 0])


def test_a_single_world_matches_the_pure_jax_solve(solve_args):
    """A world alone is solved in a tile of one float (scalar code, not the vector code of
    a batch): as a batch of one (batch-last, bs = (1,)) and as one world (bs = ()) it
    gives the pure-JAX solve to float32 round-off, for each of three worlds."""
    from physcap_jax.sim import solver

    topo, args = solve_args
    reference = jit(lambda a: solver._solve_jax(topo, *a))
    kernel = jit(lambda a: solver._solve_native(topo, *a))
    for i in (0, 5, 10):
        one = jax.tree_util.tree_map(lambda x, i=i: x[..., i:i + 1], args)
        ref, got = reference(one), kernel(one)
        got0 = kernel(jax.tree_util.tree_map(lambda x: x[..., 0], one))
        for name, a, b, c in zip(("v", "p", "lam", "rmax", "rrms"), ref, got, got0):
            a, b, c = np.asarray(a), np.asarray(b), np.asarray(c)
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5 * (np.abs(a).max() + 1e-3),
                                       err_msg=f"{name} world {i}")
            np.testing.assert_array_equal(c, b[..., 0], err_msg=f"{name} world {i}")


def _pinned(topo, args, slots, worlds):
    """`solve_args` with the three rows of contact `slots` pinned to zero (bounds [0, 0],
    friction 0, pseudo bounds [0, 0], no warm start) in the worlds `worlds` (a slice)."""
    rows, v, minv, iinv, lam0, omega, beta = args
    idx = np.concatenate([topo.contact_row_start + 3 * np.asarray(slots) + k
                          for k in range(3)])
    z = lambda x: x.at[idx, worlds].set(0.0)
    names = ("lo", "hi", "mu", "plo", "phi")
    rows = eqx.tree_at(lambda r: [getattr(r, k) for k in names], rows,
                       [z(getattr(rows, k)) for k in names])
    return (rows, v, minv, iinv, z(lam0), omega, beta), idx


def test_rows_pinned_to_zero_are_skipped_to_the_same_bits(solve_args):
    """The kernel leaves out of its sweeps the rows pinned to zero in every world of a
    tile (SolverOptions.contact_skip's far contacts, motors without torque). Ten contact
    slots that do not push pinned in all 11 worlds and those that push in world 9 pinned
    in world 9 only: the solve matches the pure-JAX solve, which sweeps every row, to float32
    round-off; the pinned impulses are exactly zero; and world 9 alone, whose tile of one
    skips them, gives the bits it gets in the batch, whose tile sweeps them for the
    other worlds."""
    from physcap_jax.sim import solver

    topo, args = solve_args
    kernel = jit(lambda a: solver._solve_native(topo, *a))
    lam_n = np.asarray(kernel(args)[2])[topo.contact_row_start::3][:topo.ncp]
    pushing = np.nonzero((lam_n[:, 9] > 0) & (lam_n[:, :9].max(1) > 0))[0]
    free = np.nonzero(lam_n.max(1) == 0)[0]
    assert len(pushing) >= 2 and len(free) >= 10
    args, idx_all = _pinned(topo, args, free[:10], slice(None))
    args, idx_9 = _pinned(topo, args, pushing[:4], slice(9, 10))
    got = kernel(args)
    ref = jit(lambda a: solver._solve_jax(topo, *a))(args)
    for name, a, b in zip(("v", "p", "lam", "rmax", "rrms"), ref, got):
        a, b = np.asarray(a), np.asarray(b)
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5 * (np.abs(a).max() + 1e-3),
                                   err_msg=name)
    lam = np.asarray(got[2])
    assert np.all(lam[idx_all] == 0) and np.all(lam[idx_9, 9] == 0)
    assert np.abs(lam[idx_9][:, :9]).max() > 0  # the other worlds' rows push
    alone = kernel(jax.tree_util.tree_map(lambda x: x[..., 9:10], args))
    for name, x, y in zip(("v", "p", "lam", "rmax", "rrms"), got, alone):
        np.testing.assert_array_equal(np.asarray(x)[..., 9], np.asarray(y)[..., 0],
                                      err_msg=name)


def test_vmap_of_a_batch_last_solve_is_one_kernel_call(solve_args):
    """`jax.vmap` over batch-last solves (a leading mapped axis in front of the trailing
    worlds) merges the two into the kernel's worlds: the same bits as solving the worlds
    of each slice as their own batch, in one custom call."""
    from physcap_jax.sim import solver

    topo, args = solve_args
    a = jax.tree_util.tree_map(lambda x: x[..., :4], args)
    b = jax.tree_util.tree_map(lambda x: x[..., 4:8], args)
    both = jax.tree_util.tree_map(lambda x, y: jnp.stack([x, y]), a, b)
    f = lambda z: solver._solve_native(topo, *z)
    mapped = jax.vmap(f)
    assert jax.jit(mapped).lower(both).as_text().count(native._TARGET) == 1
    got = jit(mapped)(both)
    for k, part in enumerate((a, b)):
        ref = jit(f)(part)
        for x, y in zip(got, ref):
            np.testing.assert_array_equal(np.asarray(x)[k], np.asarray(y))


def test_vmap_of_the_single_world_step_is_the_batch_step(worlds):
    """`jax.vmap(step)` reaches the kernel through its batching rule (the mapped axis
    joins the kernel's worlds): the same states as `step_batch`."""
    model, states, ctrl = worlds[0]
    a, _ = jit(jax.vmap(lambda s: step(model, s, ctrl)))(states)
    b, _ = jit(lambda s: step_batch(model, s, ctrl, ctrl_axes=None))(states)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-6)


def test_the_environment_switch_turns_the_kernel_off():
    code = "from physcap_jax.sim import native; print(native.available())"
    env = dict(os.environ, PHYSCAP_NATIVE="0")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, check=True)
    assert out.stdout.strip() == "False"


def test_the_kernel_is_in_cpu_programs_only(worlds):
    """`jax.lax.platform_dependent` keeps the kernel out of programs lowered for other
    platforms: a step lowered for CUDA (no GPU needed) has no custom call and runs the
    pure-JAX solve; the same step lowered for the CPU calls the kernel."""
    from jax import export

    model, states, ctrl = worlds[0]
    s = jax.tree_util.tree_map(lambda x: x[0], states)
    f = jax.jit(lambda s: step(model, s, ctrl))
    assert native._TARGET in f.lower(s).as_text()
    cuda = export.export(f, platforms=["cuda"])(s).mlir_module()
    assert native._TARGET not in cuda and "stablehlo.while" in cuda


def test_a_build_for_one_vector_width_gives_the_same_bits(solve_args, tmp_path,
                                                          monkeypatch):
    """The kernel compiled for AVX2 only (scripts/bench_isa_cap.py's build, loaded as
    `PHYSCAP_NATIVE_LIB` would) solves the same rows to the same bits as the installed
    build, which picks its widest clone at load time: no fused multiply-add, the same
    operations in the same order at either width."""
    import ctypes
    import importlib.util
    import platform
    import shutil

    from physcap_jax.bench.machine import cpu_flags
    from physcap_jax.sim import solver

    if platform.machine() != "x86_64" or "avx2" not in cpu_flags():
        pytest.skip("needs an x86-64 CPU with AVX2")
    if shutil.which("g++") is None:
        pytest.skip("needs g++")
    spec = importlib.util.spec_from_file_location(
        "bench_isa_cap", os.path.join(os.path.dirname(__file__), "..", "scripts",
                                      "bench_isa_cap.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    lib = ctypes.cdll.LoadLibrary(str(mod.build_avx2_kernel(tmp_path)))
    topo, args = solve_args
    ref = jit(lambda a: solver._solve_native(topo, *a))(args)
    target = "physcap_pgs_solve_avx2_test"
    jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(lib.PhyscapPgsSolve),
                                platform="cpu")
    monkeypatch.setattr(native, "_TARGET", target)
    program = jax.jit(lambda a: solver._solve_native(topo, *a))
    assert target in program.lower(args).as_text()
    got = program(args)
    for name, a, b in zip(("v", "p", "lam", "rmax", "rrms"), ref, got):
        np.testing.assert_array_equal(np.asarray(b), np.asarray(a), err_msg=name)
