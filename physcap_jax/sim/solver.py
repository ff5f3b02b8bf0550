"""Projected Gauss-Seidel for the lo-hi LCP of the constraint rows (thesis 3.2.2.7).

Rows are grouped into blocks that act on the same two bodies (a joint's articulation,
limit and motor rows; a body's contact rows), and blocks into colours in which no two
blocks share a dynamic body. A sweep visits the colours in turn; inside a colour every
block runs its rows in sequence, all blocks (and all worlds of a batch) at once. The
sequential chain per sweep is the sum over colours of the longest block, independent of
the number of blocks. Friction bounds +-mu lambda_n are re-read from the current normal
impulse at every visit (3.4.4); the sweep count is static (no data-dependent loops), so
`jax.grad` and `jax.vmap` work and batched worlds never wait for each other.

Layout: every array may carry trailing batch axes `bs` (batch-last), e.g. v (nb, 6, *bs).
With bs = () this is the single-world solver; `step_batch` calls it with bs = (B,) so
that every row update is a contiguous vector operation over the worlds of a chunk.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _bcast(a, ndim):
    """Append singleton axes so `a` broadcasts against arrays of `ndim` leading axes."""
    return a.reshape(a.shape + (1,) * (ndim - a.ndim)) if a.ndim < ndim else a


def solve(topo, rows, v, minv, iinv, lam0, omega):
    """Solve for row impulses and apply them.

    Args:
        topo: the static Topology (row layout, colours, sweep count).
        rows: flat Rows; jx/jy (R, 6, *bs), rhs/cfm/lo/hi/mu (R, *bs).
        v: (nb, 6, *bs) velocities [linear, angular] before constraint impulses.
        minv: (nb, *bs) inverse masses; iinv: (nb, 3, 3, *bs) world inverse inertias.
        lam0: (R, *bs) initial impulses (warm start; zeros for a cold start).
        omega: over-relaxation factor, () or (*bs).

    Returns:
        (v_new (nb, 6, *bs), pseudo velocities (nb, 6, *bs) (zero without split impulse),
         lam (R, *bs), residual_max (*bs), residual_rms (*bs))
    """
    nb = v.shape[0]
    bs = v.shape[2:]
    dtype = v.dtype
    nrow = topo.nrows
    bx = np.asarray(topo.row_bx, int)
    by = np.asarray(topo.row_by, int)
    zb = lambda *s: jnp.zeros(s + bs, dtype)
    v_ext = jnp.concatenate([v, zb(1, 6)], 0)
    minv_ext = jnp.concatenate([minv, zb(1)], 0)
    iinv_ext = jnp.concatenate([iinv, zb(1, 3, 3)], 0)

    def minv_j(j, b):
        lin = minv_ext[b][:, None] * j[:, :3]
        ang = jnp.sum(iinv_ext[b] * j[:, None, 3:], axis=2)
        return jnp.concatenate([lin, ang], 1)

    mx = minv_j(rows.jx, bx)
    my = minv_j(rows.jy, by)
    diag = jnp.sum(rows.jx * mx, 1) + jnp.sum(rows.jy * my, 1) + rows.cfm
    dinv = jnp.where(diag > 1e-12, 1.0 / jnp.where(diag > 1e-12, diag, 1.0), 0.0)

    lam0 = jnp.clip(lam0, rows.lo, rows.hi)
    v_ext = v_ext.at[bx].add(mx * lam0[:, None]).at[by].add(my * lam0[:, None])
    v_ext = v_ext.at[nb].set(0.0)

    def pad(a):
        return jnp.concatenate([a, jnp.zeros((1,) + a.shape[1:], a.dtype)], 0)

    omega = jnp.asarray(omega, dtype)
    split = topo.split_impulse
    flat = {k: pad(a) for k, a in dict(jx=rows.jx, jy=rows.jy, mx=mx, my=my, rhs=rows.rhs,
                                       cfm=rows.cfm, lo=rows.lo, hi=rows.hi, mu=rows.mu,
                                       dinv=dinv, lam=lam0, prhs=rows.prhs, plo=rows.plo,
                                       phi=rows.phi).items()}
    # rows whose pseudo impulse is always 0 (motors, friction) need no pseudo update
    pkind = np.concatenate([np.asarray(_static_pseudo(topo), bool), [False]])
    cols = []
    for cbx, cby, idx, floc in topo.colours:
        idx = np.asarray(idx, int)
        floc = np.asarray(floc, int)
        # blocks against the static world need no second body
        world_only = bool(np.all(np.asarray(cby) == nb))
        keys = ["jx", "mx", "rhs", "cfm", "lo", "hi", "mu", "dinv", "prhs", "plo", "phi"]
        if not world_only:
            keys += ["jy", "my"]
        fcol = []
        for j in range(idx.shape[1]):
            f = set(floc[:, j].tolist()) - {-1}
            if len(f) > 1:
                raise ValueError("friction rows of one colour column must share a normal row")
            fcol.append(f.pop() if f else -1)
        # per column, only the data the update needs
        per_col = []
        for j in range(idx.shape[1]):
            ks = [k for k in keys if not (fcol[j] >= 0 and k in ("lo", "hi"))]
            if fcol[j] < 0:
                ks = [k for k in ks if k != "mu"]
            if not (split and pkind[idx[:, j]].any()):
                ks = [k for k in ks if k not in ("prhs", "plo", "phi")]
            per_col.append({k: flat[k][idx[:, j]] for k in ks})
        cols.append((np.asarray(cbx, int), np.asarray(cby, int), per_col, fcol, world_only))

    def sweep(_, carry):
        v_c, p_c, lams, plams = carry
        new_lams, new_plams = [], []
        for (cbx, cby, per_col, fcol, world_only), lcols, pcols in zip(cols, lams, plams):
            vx = v_c[cbx]
            vy = None if world_only else v_c[cby]
            px = p_c[cbx]
            py = None if world_only else p_c[cby]
            lcols = list(lcols)
            pcols = list(pcols)
            for j, g in enumerate(per_col):
                if "prhs" in g:  # split impulse: the same row on the pseudo velocities
                    pl = pcols[j]
                    pv = jnp.sum(g["jx"] * px, 1)
                    if not world_only:
                        pv = pv + jnp.sum(g["jy"] * py, 1)
                    pn = jnp.clip(pl + omega * (g["prhs"] - pv - g["cfm"] * pl) * g["dinv"],
                                  g["plo"], g["phi"])
                    dp = (pn - pl)[:, None]
                    px = px + g["mx"] * dp
                    if not world_only:
                        py = py + g["my"] * dp
                    pcols[j] = pn
                l = lcols[j]
                jv = jnp.sum(g["jx"] * vx, 1)
                if not world_only:
                    jv = jv + jnp.sum(g["jy"] * vy, 1)
                dl = (g["rhs"] - jv - g["cfm"] * l) * g["dinv"]
                if fcol[j] >= 0:
                    bound = g["mu"] * lcols[fcol[j]]
                    lo, hi = -bound, bound
                else:
                    lo, hi = g["lo"], g["hi"]
                ln = jnp.clip(l + omega * dl, lo, hi)
                d = (ln - l)[:, None]
                vx = vx + g["mx"] * d
                if not world_only:
                    vy = vy + g["my"] * d
                lcols[j] = ln
            v_c = v_c.at[cbx].set(vx)
            p_c = p_c.at[cbx].set(px)
            if not world_only:
                v_c = v_c.at[cby].set(vy)
                p_c = p_c.at[cby].set(py)
            new_lams.append(tuple(lcols))
            new_plams.append(tuple(pcols))
        return v_c.at[nb].set(0.0), p_c.at[nb].set(0.0), new_lams, new_plams

    lams = [tuple(flat["lam"][np.asarray(idx, int)[:, j]] for j in range(len(per_col)))
            for (_, _, per_col, _, _), (_, _, idx, _) in zip(cols, topo.colours)]
    plams = [tuple(jnp.zeros_like(c) for c in lc) for lc in lams]
    p_ext = jnp.zeros_like(v_ext)
    v_ext, p_ext, lams, _ = jax.lax.fori_loop(0, topo.nsweeps, sweep,
                                              (v_ext, p_ext, lams, plams))

    lam = jnp.zeros((nrow + 1,) + bs, dtype)
    for (_, _, idx, _), lc in zip(topo.colours, lams):
        idx = np.asarray(idx, int)
        for j, col in enumerate(lc):
            lam = lam.at[idx[:, j]].set(col)
    lam = lam[:nrow]
    # LCP residual with the final velocities (projected on the active bounds)
    jv = jnp.sum(rows.jx * v_ext[bx], 1) + jnp.sum(rows.jy * v_ext[by], 1)
    res = jv + rows.cfm * lam - rows.rhs
    fr = np.asarray(topo.row_friction_of, int)
    isf = _bcast(jnp.asarray(fr >= 0), res.ndim)
    fr_bound = jnp.where(isf, rows.mu * lam[np.maximum(fr, 0)], 0.0)
    lo = jnp.where(isf, -fr_bound, rows.lo)
    hi = jnp.where(isf, fr_bound, rows.hi)
    tol = 1e-7
    at_lo = lam <= lo + tol
    at_hi = lam >= hi - tol
    viol = jnp.where(at_lo & at_hi, 0.0, jnp.where(at_lo, jnp.minimum(res, 0.0),
                                                   jnp.where(at_hi, jnp.maximum(res, 0.0), res)))
    return (v_ext[:nb], p_ext[:nb], lam, jnp.max(jnp.abs(viol), 0),
            jnp.sqrt(jnp.mean(viol * viol, 0)))


def _static_pseudo(topo):
    """Per flat row: True where the split-impulse pseudo row can be non-zero (joints,
    limits, contact normals), False for motors and friction rows."""
    out = [True] * topo.nrows
    for r in range(topo.motor_row_start, topo.contact_row_start):
        out[r] = False
    for r, f in enumerate(topo.row_friction_of):
        if f >= 0:
            out[r] = False
    return out
