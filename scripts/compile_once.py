"""First and later calls of the simulator's entry points from plain Python (compile once).

    python scripts/compile_once.py [--worlds 8] [--steps 30]

Prints the seconds of each call: the first compiles, the later ones reuse the program.
Run with PHYSCAP_CACHE_DIR unset and no earlier `enable_cache` (the default of a plain
Python session), so the first call really compiles.
"""

import argparse
import time

import jax
import jax.numpy as jnp

from physcap_jax.sim.setup import standing_world
from physcap_jax.sim.step import rollout_batch, step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=8)
    ap.add_argument("--steps", type=int, default=30)
    args = ap.parse_args()
    w = standing_world("vondrak18")
    states = jax.tree_util.tree_map(lambda x: jnp.stack([x] * args.worlds), w.state)
    for i in range(3):
        t = time.perf_counter()
        f, _ = rollout_batch(w.model, states, w.ctrl, args.steps)
        f.xpos.block_until_ready()
        print(f"rollout_batch ({args.worlds} worlds x {args.steps} steps) call {i + 1}: "
              f"{time.perf_counter() - t:.3f} s")
    for i in range(3):
        t = time.perf_counter()
        s, _ = step(w.model, w.state, w.ctrl)
        s.xpos.block_until_ready()
        print(f"step call {i + 1}: {time.perf_counter() - t:.4f} s")
    t = time.perf_counter()
    s = w.state
    for _ in range(100):
        s, _ = step(w.model, s, w.ctrl)
    s.xpos.block_until_ready()
    dt = time.perf_counter() - t
    print(f"100 steps in a Python loop: {dt:.3f} s ({100 / dt:.0f} steps/s)")


if __name__ == "__main__":
    main()
