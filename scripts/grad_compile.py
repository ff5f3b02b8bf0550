"""Compile time of `jax.grad` through a rollout: the README's gradient example.

    loss(target) = rollout(w.model, w.state, with_target(target), 40)[0].xpos[3, 2]

with `w = standing_world("vondrak18")` (head height after 40 steps as a function of the
37 motor targets). Measures, for the forward `jit(loss)` and the gradient
`jit(jax.grad(loss))` (`physcap_jax.sim.compile.jit`), the seconds of `.lower()` (tracing,
AD, lowering to StableHLO) and of `.compile()` (XLA) separately, the size of the jaxpr
(equations, counting those of nested loops) and the run time of the compiled program.
The persistent compilation cache is off, so every compile is a real one.

`--fd` also compares the float32 gradient with float64 central differences of the same
loss (the model cast to float64, steps `--eps`), per motor target.

    .venv/bin/python scripts/grad_compile.py [--steps 40] [--checkpoint] [--fd]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("PHYSCAP_CACHE_DIR", "off")


def _count_eqns(jaxpr) -> int:
    """Equations of a jaxpr, with those of the jaxprs nested in its loops and calls."""
    from jax._src import core

    n = 0
    for e in jaxpr.eqns:
        n += 1
        for sub in core.jaxprs_in_params(e.params):
            n += _count_eqns(sub)
    return n


def _loss(w, nsteps, checkpoint):
    import equinox as eqx

    from physcap_jax.sim.step import rollout

    def loss(target):
        ctrl = eqx.tree_at(lambda c: c.target, w.ctrl, target)
        return rollout(w.model, w.state, ctrl, nsteps, checkpoint=checkpoint)[0].xpos[3, 2]

    return loss


def _measure(name, fun, x, repeats=3):
    """Lower, compile and run `fun` at x; prints and returns the numbers."""
    import jax
    import numpy as np

    from physcap_jax.sim.compile import jit

    t0 = time.perf_counter()
    eqns = _count_eqns(jax.make_jaxpr(fun)(x).jaxpr)
    t1 = time.perf_counter()
    lowered = jit(fun).lower(x)
    t2 = time.perf_counter()
    compiled = lowered.compile()
    t3 = time.perf_counter()
    out = jax.block_until_ready(compiled(x))
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(x))
        runs.append(time.perf_counter() - t)
    row = dict(eqns=eqns, trace_s=t1 - t0, lower_s=t2 - t1, compile_s=t3 - t2,
               run_ms=1e3 * min(runs))
    print(f"{name:5s} jaxpr {eqns:6d} eqns (trace {row['trace_s']:.1f} s)  "
          f"lower {row['lower_s']:.1f} s  compile {row['compile_s']:.1f} s  "
          f"run {row['run_ms']:.0f} ms", flush=True)
    return np.asarray(out), row


def _float64_differences(w, nsteps, eps):
    """Central differences (37,) of the loss in float64: the float32 world `w` cast to
    float64 (x64 switched on for the rest of the process)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from physcap_jax.sim.compile import jit

    arrays = lambda a: isinstance(a, (jax.Array, np.ndarray))
    w = jax.tree_util.tree_map(lambda a: np.asarray(a) if arrays(a) else a, w)
    jax.config.update("jax_enable_x64", True)
    up = lambda a: jnp.asarray(a, jnp.float64 if a.dtype == np.float32 else a.dtype)
    w = jax.tree_util.tree_map(lambda a: up(a) if arrays(a) else a, w)
    loss = _loss(w, nsteps, False)
    x = np.asarray(w.ctrl.target, np.float64)
    eye = np.eye(x.shape[0])
    many = jit(jax.vmap(loss))
    return {e: (np.asarray(many(x + e * eye)) - np.asarray(many(x - e * eye))) / (2 * e)
            for e in eps}


def _differences_in_a_subprocess(nsteps, eps):
    """`_float64_differences` in a fresh process (x64 must be on before the simulator's
    cached index arrays are made); returns {eps: (37,) differences}."""
    import subprocess
    import sys
    import tempfile

    import numpy as np

    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "fd.npz")
        subprocess.run([sys.executable, os.path.abspath(__file__), "--steps", str(nsteps),
                        "--eps", *map(str, eps), "--fd-out", out], check=True)
        with np.load(out) as z:
            return {e: z[f"fd{i}"] for i, e in enumerate(eps)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--checkpoint", action="store_true",
                    help="rollout(..., checkpoint=True): each step rematerialised")
    ap.add_argument("--fd", action="store_true",
                    help="compare with float64 central differences")
    ap.add_argument("--eps", type=float, nargs="+", default=[1e-3, 1e-4])
    ap.add_argument("--no-forward", action="store_true", help="measure the gradient only")
    ap.add_argument("--save", help="with --fd: write g and the differences to this .npz")
    ap.add_argument("--fd-out", help=argparse.SUPPRESS)  # the subprocess of --fd
    args = ap.parse_args(argv)
    if args.fd_out:
        import numpy as np

        from physcap_jax.sim.setup import standing_world

        fd = _float64_differences(standing_world("vondrak18"), args.steps, args.eps)
        np.savez(args.fd_out, **{f"fd{i}": fd[e] for i, e in enumerate(args.eps)})
        return

    import platform

    import jax
    import numpy as np

    from physcap_jax.sim.setup import standing_world

    jax.config.update("jax_compilation_cache_dir", None)
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    import physcap_jax

    print(f"CPU {cpu}, {os.cpu_count()} cores; jax {jax.__version__}; "
          f"physcap_jax from {os.path.dirname(physcap_jax.__file__)}; "
          f"{args.steps} steps{' checkpointed' if args.checkpoint else ''}", flush=True)
    w = standing_world("vondrak18")
    loss = _loss(w, args.steps, args.checkpoint)
    x = w.ctrl.target
    if not args.no_forward:
        _measure("fwd", loss, x)
    g, _ = _measure("grad", jax.grad(loss), x)
    print("grad finite:", bool(np.all(np.isfinite(g))), " max |g|:", float(np.abs(g).max()))
    if args.fd:
        fd = _differences_in_a_subprocess(args.steps, args.eps)
        ref = fd[args.eps[0]]
        smooth = np.ones_like(ref, bool)
        for e in args.eps[1:]:
            smooth &= np.abs(fd[e] - ref) < 0.2 * np.abs(ref) + 0.05
        rel = np.abs(g - ref) / (np.abs(ref) + 0.05)
        big = np.abs(ref) > 0.05
        print(f"float64 central differences (eps {args.eps[0]:g}; smooth where eps "
              f"{', '.join(f'{e:g}' for e in args.eps[1:])} agree): {smooth.sum()} of "
              f"{ref.size} DOFs smooth; relative error |g - fd| / (|fd| + 0.05) on them: "
              f"median {np.median(rel[smooth]):.3f}, worst {rel[smooth].max():.3f}; "
              f"max |fd| {np.abs(ref).max():.3f}, max |g - fd| {np.abs(g - ref).max():.4f}; "
              f"signs right where |fd| > 0.05: "
              f"{int(np.sum((np.sign(g) == np.sign(ref)) & big))} of {int(big.sum())}")
        # scale-free: the loss is flat in most targets (|fd| << 0.05)
        cos = float(g @ ref / (np.linalg.norm(g) * np.linalg.norm(ref)))
        print(f"cosine(g, fd) {cos:.3f}; |g - fd| / |fd| (norms) "
              f"{np.linalg.norm(g - ref) / np.linalg.norm(ref):.3f}")
        if args.save:
            np.savez(args.save, g=g, **{f"fd_{e:g}": fd[e] for e in args.eps})

if __name__ == "__main__":
    main()
