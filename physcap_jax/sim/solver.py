"""Projected Gauss-Seidel for the lo-hi LCP of the constraint rows (thesis 3.2.2.7).

Rows are grouped into blocks that act on the same two bodies (a joint's articulation,
limit and motor rows; a body's contact rows), and blocks into colours in which no two
blocks share a dynamic body. A sweep visits the colours in turn; inside a colour every
block runs its rows in sequence, all blocks (and all vmapped worlds) at once. The
sequential chain per sweep is the sum over colours of the longest block, independent of
the number of blocks. Friction bounds +-mu lambda_n are re-read from the current normal
impulse at every visit (3.4.4); the sweep count is static (no data-dependent loops), so
`jax.grad` and `jax.vmap` work and vmapped worlds never wait for each other.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def solve(topo, rows, v, minv, iinv, lam0, omega):
    """Solve for row impulses and apply them.

    Args:
        topo: the static Topology (row layout, colours, sweep count).
        rows: flat Rows (R rows).
        v: (nb, 6) velocities [linear, angular] before constraint impulses.
        minv: (nb,) inverse masses; iinv: (nb, 3, 3) world inverse inertias.
        lam0: (R,) initial impulses (warm start; zeros for a cold start).
        omega: over-relaxation factor.

    Returns:
        (v_new (nb, 6), lam (R,), residual_max, residual_rms)
    """
    nb = v.shape[0]
    dtype = v.dtype
    nrow = topo.nrows
    bx = np.asarray(topo.row_bx, int)
    by = np.asarray(topo.row_by, int)
    v_ext = jnp.concatenate([v, jnp.zeros((1, 6), dtype)], 0)
    minv_ext = jnp.concatenate([minv, jnp.zeros((1,), dtype)])
    iinv_ext = jnp.concatenate([iinv, jnp.zeros((1, 3, 3), dtype)], 0)

    def minv_j(j, b):
        return jnp.concatenate([minv_ext[b][:, None] * j[:, :3],
                                jnp.einsum("rij,rj->ri", iinv_ext[b], j[:, 3:])], -1)

    mx = minv_j(rows.jx, bx)
    my = minv_j(rows.jy, by)
    diag = jnp.sum(rows.jx * mx, -1) + jnp.sum(rows.jy * my, -1) + rows.cfm
    dinv = jnp.where(diag > 1e-12, 1.0 / jnp.where(diag > 1e-12, diag, 1.0), 0.0)

    lam0 = jnp.clip(lam0, rows.lo, rows.hi)
    v_ext = v_ext.at[bx].add(mx * lam0[:, None]).at[by].add(my * lam0[:, None])
    v_ext = v_ext.at[nb].set(0.0)

    def pad(a):
        return jnp.concatenate([a, jnp.zeros((1,) + a.shape[1:], a.dtype)], 0)

    flat = {k: pad(a) for k, a in dict(jx=rows.jx, jy=rows.jy, mx=mx, my=my, rhs=rows.rhs,
                                       cfm=rows.cfm, lo=rows.lo, hi=rows.hi, mu=rows.mu,
                                       dinv=dinv, lam=lam0).items()}
    cols = []
    for cbx, cby, idx, floc in topo.colours:
        idx = np.asarray(idx, int)
        floc = np.asarray(floc, int)
        g = {k: a[idx] for k, a in flat.items()}
        fcol = []
        for j in range(idx.shape[1]):
            f = set(floc[:, j].tolist()) - {-1}
            if len(f) > 1:
                raise ValueError("friction rows of one colour column must share a normal row")
            fcol.append(f.pop() if f else -1)
        cols.append((np.asarray(cbx, int), np.asarray(cby, int), g, fcol))

    def sweep(_, carry):
        v_c, lams = carry
        new_lams = []
        for (cbx, cby, g, fcol), lam in zip(cols, lams):
            vx = v_c[cbx]
            vy = v_c[cby]
            lcols = [lam[:, j] for j in range(lam.shape[1])]
            for j in range(lam.shape[1]):
                l = lcols[j]
                jv = jnp.sum(g["jx"][:, j] * vx, -1) + jnp.sum(g["jy"][:, j] * vy, -1)
                dl = (g["rhs"][:, j] - jv - g["cfm"][:, j] * l) * g["dinv"][:, j]
                if fcol[j] >= 0:
                    bound = g["mu"][:, j] * lcols[fcol[j]]
                    lo, hi = -bound, bound
                else:
                    lo, hi = g["lo"][:, j], g["hi"][:, j]
                ln = jnp.clip(l + omega * dl, lo, hi)
                d = (ln - l)[:, None]
                vx = vx + g["mx"][:, j] * d
                vy = vy + g["my"][:, j] * d
                lcols[j] = ln
            v_c = v_c.at[cbx].set(vx).at[cby].set(vy)
            new_lams.append(jnp.stack(lcols, 1))
        return v_c.at[nb].set(0.0), new_lams

    lams = [g["lam"] for _, _, g, _ in cols]
    v_ext, lams = jax.lax.fori_loop(0, topo.nsweeps, sweep, (v_ext, lams))

    lam = jnp.zeros((nrow + 1,), dtype)
    for (_, _, _, _), (_, _, idx, _), lc in zip(cols, topo.colours, lams):
        lam = lam.at[np.asarray(idx, int).reshape(-1)].set(lc.reshape(-1))
    lam = lam[:nrow]
    # LCP residual with the final velocities (projected on the active bounds)
    jv = jnp.sum(rows.jx * v_ext[bx], -1) + jnp.sum(rows.jy * v_ext[by], -1)
    res = jv + rows.cfm * lam - rows.rhs
    fr = np.asarray(topo.row_friction_of, int)
    fr_bound = jnp.where(fr >= 0, rows.mu * lam[np.maximum(fr, 0)], 0.0)
    lo = jnp.where(fr >= 0, -fr_bound, rows.lo)
    hi = jnp.where(fr >= 0, fr_bound, rows.hi)
    tol = 1e-7
    at_lo = lam <= lo + tol
    at_hi = lam >= hi - tol
    viol = jnp.where(at_lo & at_hi, 0.0, jnp.where(at_lo, jnp.minimum(res, 0.0),
                                                   jnp.where(at_hi, jnp.maximum(res, 0.0), res)))
    return v_ext[:nb], lam, jnp.max(jnp.abs(viol)), jnp.sqrt(jnp.mean(viol * viol))
