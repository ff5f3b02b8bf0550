"""Exemplar-database query throughput (thesis 4.2.2.1) against database size.

    .venv/bin/python scripts/bench_exemplars.py [--particles 1000] [--sizes 1000,10000,50000]
                                                [--k 8] [--json]

For each database size N (vondrak18 dimensions: 39 pose + 43 velocity features), one
batched JAX query of P particles (`physcap_jax.mocap.exemplars.query`, jit, chunked
top_k) is timed after compilation, and in the same run:

- numpy_loop: a naive loop over particles, numpy distances to all N exemplars +
  argpartition (timed on a subset of the particles, rate per query);
- numpy_batched: the same algorithm as the JAX query (matrix products), in numpy;
- ckdtree: scipy cKDTree (workers=1) on the concatenated weighted whitened features, i.e.
  Euclidean distance on [w zp, (1 - w) zv], which is not the thesis metric (w d_p +
  (1 - w) d_v) but the nearest tree-searchable one; build time excluded.

The data are random walks in q (only sizes matter for the timing). Output: a table, or
with --json the benchmark JSON list of docs/formats.md (unit "queries"; ratio = per_s /
reference_per_s).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from physcap_jax.mocap.exemplars import build_database, dynamic_features, query  # noqa: E402

__all__ = ["main"]

NDOF = 43


def _walk(n, rng):
    q = np.cumsum(rng.normal(scale=0.02, size=(n + 1, NDOF)), 0)
    qd = rng.normal(size=(n + 1, NDOF))
    return q, qd


def _rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _timeit(fn, min_time=1.0, max_reps=50):
    reps, t0 = 0, time.perf_counter()
    while True:
        fn()
        reps += 1
        el = time.perf_counter() - t0
        if el >= min_time or reps >= max_reps:
            return el / reps


def _bench(n, P, k, args, rng):
    rows = []
    db = build_database([_walk(n, rng)])
    qq, qqd = _walk(P - 1, rng)
    qj, qdj = jnp.asarray(qq, jnp.float32), jnp.asarray(qqd, jnp.float32)
    t0 = time.perf_counter()
    jax.block_until_ready(query(db, qj, qdj, k=k))
    compile_s = time.perf_counter() - t0
    t_jax = _timeit(lambda: jax.block_until_ready(query(db, qj, qdj, k=k)))
    idx_jax = np.asarray(query(db, qj, qdj, k=k)[0])
    # numpy references on the same whitened data
    zp_db, zv_db = np.asarray(db.zp, np.float64), np.asarray(db.zv, np.float64)
    w = float(db.w)
    pose, vel = (np.asarray(a, np.float64) for a in dynamic_features(qq, qqd))
    lp, lv = np.asarray(db.chol_p, np.float64), np.asarray(db.chol_v, np.float64)
    zp = np.linalg.solve(lp, (pose - np.asarray(db.mean_p)).T).T
    zv = np.linalg.solve(lv, (vel - np.asarray(db.mean_v)).T).T

    def loop(m):
        out = []
        for i in range(m):
            d = (w * np.linalg.norm(zp_db - zp[i], axis=1)
                 + (1 - w) * np.linalg.norm(zv_db - zv[i], axis=1))
            j = np.argpartition(d, k)[:k]
            out.append(j[np.argsort(d[j])])
        return np.array(out)

    m = min(args.loop_particles, P)
    t_loop = _timeit(lambda: loop(m), min_time=0.5, max_reps=5) / m * P
    agree = float(np.mean([set(a) == set(b) for a, b in zip(loop(m), idx_jax[:m])]))

    def batched():
        dp = np.sqrt(np.maximum((zp ** 2).sum(1)[:, None] + (zp_db ** 2).sum(1)[None]
                                - 2 * zp @ zp_db.T, 0))
        dv = np.sqrt(np.maximum((zv ** 2).sum(1)[:, None] + (zv_db ** 2).sum(1)[None]
                                - 2 * zv @ zv_db.T, 0))
        d = w * dp + (1 - w) * dv
        return np.argpartition(d, k, axis=1)[:, :k]

    t_np = _timeit(batched, min_time=0.5, max_reps=5)
    res = {"jax": t_jax, "numpy_loop": t_loop, "numpy_batched": t_np}
    if not args.no_kdtree:
        from scipy.spatial import cKDTree

        tree = cKDTree(np.concatenate([w * zp_db, (1 - w) * zv_db], 1))
        feats = np.concatenate([w * zp, (1 - w) * zv], 1)
        mk = min(P, 200)
        res["ckdtree"] = _timeit(lambda: tree.query(feats[:mk], k=k, workers=1),
                                 min_time=0.5, max_reps=3) / mk * P
    for ref in [r for r in res if r != "jax"]:
        rows.append({"name": f"exemplar_query_N{n}", "batch": P, "per_s": P / t_jax,
                     "unit": "queries", "compile_s": compile_s, "peak_rss_mb": _rss_mb(),
                     "reference": ref, "reference_per_s": P / res[ref],
                     "ratio": res[ref] / t_jax, "k": k, "db_size": n,
                     "loop_agreement": agree, "device": jax.devices()[0].platform})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--particles", type=int, default=1000)
    ap.add_argument("--sizes", default="1000,10000,50000")
    ap.add_argument("--k", type=int, default=8)
    ap.add_argument("--loop-particles", type=int, default=50,
                    help="particles timed in the naive loop (default: %(default)s)")
    ap.add_argument("--no-kdtree", action="store_true")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    P, k = args.particles, args.k
    rows = []
    for n in (int(x) for x in args.sizes.split(",")):
        rows += _bench(n, P, k, args, rng)
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        print(f"{'N':>7s} {'P':>5s} {'jax q/s':>10s} {'reference':>14s} {'ref q/s':>10s} "
              f"{'ratio':>7s}  device={jax.devices()[0].platform} k={k}")
        for r in rows:
            print(f"{r['db_size']:7d} {r['batch']:5d} {r['per_s']:10.0f} {r['reference']:>14s} "
                  f"{r['reference_per_s']:10.0f} {r['ratio']:7.1f}")
        print(f"(loop agreement on neighbour sets: "
              f"{min(r['loop_agreement'] for r in rows):.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
