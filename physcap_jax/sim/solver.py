"""Projected Gauss-Seidel for the lo-hi LCP of the constraint rows (thesis 3.2.2.7).

Rows are grouped into blocks that act on the same two bodies (a joint's articulation,
limit and motor rows; a body's contact rows), and blocks into colours in which no two
blocks share a dynamic body. A sweep visits the colours in turn; inside a colour every
block runs its rows in sequence, all blocks (and all worlds of a batch) at once. The
sequential chain per sweep is the sum over colours of the longest block, independent of
the number of blocks. Every row update projects its impulse onto the bounds of the lo-hi
LCP (thesis eqs. 3.81-3.84); friction bounds +-mu lambda_n are re-read from the current
normal impulse at every visit (3.4.4); the sweep count is static (no data-dependent
loops), so `jax.grad` and `jax.vmap` work and batched worlds never wait for each other.
Between sweeps a heavy-ball momentum step (`momentum`, see `solve`) carries corrections
along the slowly converging directions of a heavy body on light parts (docs/design.md,
"Solver: projected Gauss-Seidel").

Layout: every array may carry trailing batch axes `bs` (batch-last), e.g. v (nb, 6, *bs).
With bs = () this is the single-world solver; `step_batch` calls it with bs = (B,) so
that every row update is a contiguous vector operation over the worlds of a chunk.

Cost model (measured, see docs/performance.md): the solve is a chain of small vector
operations, so its cost is the number of operations, not their size. The flat rows are
therefore permuted once per step into a colour-major layout, (columns, blocks, ...) per
colour, with one gather per colour for all Jacobians and one for all scalar row fields;
a column is then a static slice. Velocities are read per colour with a gather and written
back with a gather (a static index map), never a scatter; the impulses go back to the
flat row order with a single gather.

Derivatives: the unrolled columns make a large program, and automatic differentiation
of it (a linearised and a transposed copy of every column of the sweep loop) took most of
the 1.5-2.5 minutes that `jax.grad` of a rollout compiled in. `_sweeps` therefore has a
`jax.custom_jvp` rule (`_sweeps_jvp`, transposed by JAX for reverse mode) that runs the
same row updates as `_sweeps_compact`: a scan over sweeps of one scan over all columns of
all colours, blocks padded to the largest colour. The forward program is unchanged bit
for bit; under AD the primal of the sweeps comes from the compact loops (equal to float32
round-off, so a differentiated rollout's contact decisions can differ from the forward's
at round-off level) and the gradient program compiles about 3 times faster
(docs/performance.md, "Gradient compile time"; `scripts/grad_compile.py`).

The pieces of `solve`, in order: `_with_world` and `_row_arrays` (the solve's inputs in
the padded layout), `_set_up_colours` (per colour the gathered rows, M^-1 J^T, the
inverse diagonal and the warm start), `_sweeps` (the fixed number of sweeps, each
`_sweep` a `_colour_update` per colour, each of those a `_pseudo_row` and `_real_row` per
column), `_flat_impulses` and `_residual`: together `_solve_jax`, the reference. On a
CPU `solve` runs `_solve_native` instead, the same solve as one compiled kernel
(`physcap_jax.sim.native`), its rows in the order of `_entries`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from physcap_jax.sim import native

__all__ = ["solve"]

# scalar row fields, stacked along one axis for the colour gather; the initial impulse
# follows them at index _ILAM
_SCALARS = ("rhs", "cfm", "lo", "hi", "mu", "prhs", "plo", "phi")
_K = {k: i for i, k in enumerate(_SCALARS)}
_ILAM = len(_SCALARS)


def _bcast(a, ndim, lead=False):
    """Append singleton axes so `a` broadcasts against arrays of `ndim` leading axes
    (lead=True: prepend `ndim` singleton axes, for a per-world value against (..., *bs))."""
    if lead:
        return a.reshape((1,) * ndim + a.shape)
    return a.reshape(a.shape + (1,) * (ndim - a.ndim)) if a.ndim < ndim else a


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


def _colour_plan(topo, nb, pseudo, cbx, cby, idx, floc):
    """Static plan of one colour: its blocks' bodies, rows (ncol, nblk), the normal column
    bounding each friction column, the velocity write-back map and the split columns."""
    cbx = np.asarray(cbx, int)
    cby = np.asarray(cby, int)
    idx = np.asarray(idx, int)  # (nblk, ncol), padding = nrow
    floc = np.asarray(floc, int)
    nblk, ncol = idx.shape
    world_only = bool(np.all(cby == nb))
    fcol = []
    for j in range(ncol):
        f = set(floc[:, j].tolist()) - {-1}
        if len(f) > 1:
            raise ValueError("friction rows of one colour column must share a normal row")
        fcol.append(f.pop() if f else -1)
    # write-back maps: new v = concat([v, vx, vy])[wmap]
    assert np.all(cbx < nb), "the first body of a block is dynamic"
    wmap = np.arange(nb + 1)
    wmap[cbx] = nb + 1 + np.arange(nblk)
    if not world_only:
        dyn = cby < nb
        wmap[cby[dyn]] = nb + 1 + nblk + np.arange(nblk)[dyn]
    wmap[nb] = nb  # the static world stays at rest
    split_col = [bool(topo.split_impulse and pseudo[idx[:, j]].any()) for j in range(ncol)]
    return dict(cbx=cbx, cby=cby, rows=idx.T, ncol=ncol, nblk=nblk, fcol=fcol,
                world_only=world_only, wmap=wmap, split_col=split_col)


class _Plan:
    """Static (numpy) index plan of a topology's colours, built once per trace."""

    def __init__(self, topo, nb):
        nrow = topo.nrows
        pseudo = np.concatenate([np.asarray(_static_pseudo(topo), bool), [False]])
        self.colours = [_colour_plan(topo, nb, pseudo, *col) for col in topo.colours]
        # position of every flat row in the concatenated colour-major impulse vector
        flat_pos = np.full(nrow, -1, int)
        offset = 0
        for c in self.colours:
            rows_t = c["rows"]  # (ncol, nblk)
            real = rows_t < nrow
            flat_pos[rows_t[real]] = offset + np.flatnonzero(real.reshape(-1))
            offset += c["ncol"] * c["nblk"]
        assert np.all(flat_pos >= 0), "every row must belong to a colour"
        self.flat_pos = flat_pos
        self.any_split = any(any(c["split_col"]) for c in self.colours)


@functools.lru_cache(maxsize=64)
def _plan(topo, nb):
    """The static plan of a topology (Topology is hashable), built once per topology."""
    return _Plan(topo, nb)


def solve(topo, rows, v, minv, iinv, lam0, omega, momentum=0.0):
    """Solve for row impulses and apply them.

    Args:
        topo: the static Topology (row layout, colours, sweep count).
        rows: flat Rows; jx/jy (R, 6, *bs), rhs/cfm/lo/hi/mu (R, *bs).
        v: (nb, 6, *bs) velocities [linear, angular] before constraint impulses.
        minv: (nb, *bs) inverse masses; iinv: (nb, 3, 3, *bs) world inverse inertias.
        lam0: (R, *bs) initial impulses (warm start; zeros for a cold start).
        omega: over-relaxation factor, () or (*bs).
        momentum: beta of the momentum (heavy-ball) acceleration between sweeps, () or
            (*bs); 0 gives plain projected Gauss-Seidel.

    On a CPU, with `topo.native` and float32 arrays, the whole solve is the compiled
    kernel of `physcap_jax.sim.native` (`_solve_native`: the same row updates in the same
    order, equal to float32 round-off); elsewhere, or without the kernel, `_solve_jax`.
    Derivatives always come from `_solve_jax` (`_solve_native` has a custom JVP rule).

    Returns:
        (v_new (nb, 6, *bs), pseudo velocities (nb, 6, *bs) (zero without split impulse),
         lam (R, *bs), residual_max (*bs), residual_rms (*bs))
    """
    bs = v.shape[2:]
    dtype = v.dtype
    if topo.nrows == 0:
        z = jnp.zeros(bs, dtype)
        return v, jnp.zeros_like(v), jnp.zeros((0,) + bs, dtype), z, z
    omega = jnp.asarray(omega, dtype)
    momentum = jnp.asarray(momentum, dtype)
    args = (rows, v, minv, iinv, lam0, omega, momentum)
    if (topo.native and dtype == jnp.float32 and native.available()
            and all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(args))):
        return jax.lax.platform_dependent(
            *args, cpu=functools.partial(_solve_native, topo),
            default=functools.partial(_solve_jax, topo))
    return _solve_jax(topo, *args)


def _solve_jax(topo, rows, v, minv, iinv, lam0, omega, momentum):
    """The pure-JAX solve (the reference): `solve`'s arguments and results."""
    nb = v.shape[0]
    bs = v.shape[2:]
    plan = _plan(topo, nb)
    v_ext, minv_ext, iinv_ext = _with_world(v, minv, iinv)
    jac, scal = _row_arrays(rows, lam0)
    cols, v_ext = _set_up_colours(plan, jac, scal, minv_ext, iinv_ext, v_ext)
    v_ext, p_ext, lams = _sweeps(topo, plan, cols, v_ext, omega, momentum)
    lam = _flat_impulses(plan, lams, bs)
    with jax.named_scope("residual"):
        mx_, rrms = _residual(topo, plan, cols, lams, v_ext)
    return v_ext[:nb], p_ext[:nb], lam, mx_, rrms


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _solve_native(topo, rows, v, minv, iinv, lam0, omega, momentum):
    """`_solve_jax` as one call of the compiled kernel (`physcap_jax.sim.native.solve`):
    the rows in the order of the sweeps (`_entries`), set up, swept and checked in it.
    Its derivative (`_solve_native_jvp`) is the pure-JAX solve's."""
    scal = jnp.stack([getattr(rows, k) for k in _SCALARS] + [lam0], 1)
    with jax.named_scope("solve_native"):
        return native.solve(topo.nsweeps, _entries(topo, v.shape[0]), rows.jx, rows.jy,
                            scal, v, minv, iinv, omega, momentum)


@_solve_native.defjvp
def _solve_native_jvp(topo, primals, tangents):
    return jax.jvp(functools.partial(_solve_jax, topo), primals, tangents)


@functools.lru_cache(maxsize=64)
def _entries(topo, nb):
    """The static order of the kernel's row updates: per entry (a real row of a block,
    colour by colour, column by column, block by block, the order of `_sweep`) its flat
    row, its two bodies (nb: the static world), the entry of the normal row bounding a
    friction row (-1 otherwise) and whether its split-impulse pseudo row is updated."""
    plan = _plan(topo, nb)
    row, bx, by, norm, split = [], [], [], [], []
    for c in plan.colours:
        rows_t = c["rows"]
        cby = np.full(c["nblk"], nb, int) if c["world_only"] else c["cby"]
        at = {}
        for j in range(c["ncol"]):
            for i in range(c["nblk"]):
                if rows_t[j, i] < topo.nrows:
                    at[j, i] = len(row)
                    row.append(rows_t[j, i])
                    bx.append(c["cbx"][i])
                    by.append(cby[i])
                    split.append(c["split_col"][j])
                    f = c["fcol"][j]
                    norm.append(at[f, i] if f >= 0 else -1)
    i32 = lambda a: np.asarray(a, np.int32)
    return i32(row), i32(bx), i32(by), i32(norm), i32(split)


def _with_world(v, minv, iinv):
    """Velocities, inverse masses and inverse inertias with the static world appended
    (index nb, all zero)."""
    bs = v.shape[2:]
    dtype = v.dtype
    zb = lambda *s: jnp.zeros(s + bs, dtype)
    v_ext = jnp.concatenate([v, zb(1, 6)], 0)
    minv_ext = jnp.concatenate([minv, zb(1)], 0)
    iinv_ext = jnp.concatenate([iinv, zb(1, 3, 3)], 0)
    return v_ext, minv_ext, iinv_ext


def _row_arrays(rows, lam0):
    """One (R+1, 12, *bs) Jacobian array [jx, jy] and one (R+1, k, *bs) array of the scalar
    fields `_SCALARS` and the initial impulse, for the colour gathers (pad row R = 0)."""
    jac = jnp.concatenate([rows.jx, rows.jy], 1)
    scal = jnp.stack([getattr(rows, k) for k in _SCALARS] + [lam0], 1)
    pad = lambda a: jnp.concatenate([a, jnp.zeros((1,) + a.shape[1:], a.dtype)], 0)
    return pad(jac), pad(scal)


def _mass_times(minv_ext, iinv_ext, j, b):
    """M^-1 J^T of rows j (ncol, nblk, 6, *bs) on the colour's bodies b (nblk,)."""
    lin = minv_ext[b][None, :, None] * j[:, :, :3]
    ang = jnp.sum(iinv_ext[b][None] * j[:, :, None, 3:], axis=3)
    return jnp.concatenate([lin, ang], 2)


def _colour_setup(c, jac, scal, minv_ext, iinv_ext):
    """The rows of colour c in colour-major layout: Jacobians jx, jy (ncol, nblk, 6, *bs),
    M^-1 J^T mx, my, the inverse diagonal dinv of A^s = J M^-1 J^T + S (thesis eq. 3.75),
    the scalar fields sc and the initial impulses clipped to their bounds."""
    jc = jac[c["rows"]]  # (ncol, nblk, 12, *bs)
    sc = scal[c["rows"]]  # (ncol, nblk, k, *bs)
    jx = jc[:, :, :6]
    mx = _mass_times(minv_ext, iinv_ext, jx, c["cbx"])
    diag = jnp.sum(jx * mx, 2) + sc[:, :, _K["cfm"]]
    if c["world_only"]:
        jy = my = None
    else:
        jy = jc[:, :, 6:]
        my = _mass_times(minv_ext, iinv_ext, jy, c["cby"])
        diag = diag + jnp.sum(jy * my, 2)
    dinv = jnp.where(diag > 1e-12, 1.0 / jnp.where(diag > 1e-12, diag, 1.0), 0.0)
    lam_c = jnp.clip(sc[:, :, _ILAM], sc[:, :, _K["lo"]], sc[:, :, _K["hi"]])
    return dict(jx=jx, jy=jy, mx=mx, my=my, dinv=dinv, sc=sc, lam0=lam_c)


def _set_up_colours(plan, jac, scal, minv_ext, iinv_ext, v_ext):
    """`_colour_setup` of every colour, and the velocities after the warm start (the
    initial impulses applied, summed over each block's rows)."""
    nb = v_ext.shape[0] - 1
    cols = []
    dv_parts, dv_targets = [], []
    for c in plan.colours:
        d = _colour_setup(c, jac, scal, minv_ext, iinv_ext)
        dv_parts.append(jnp.sum(d["mx"] * d["lam0"][:, :, None], 0))
        dv_targets.append(c["cbx"])
        if not c["world_only"]:
            dv_parts.append(jnp.sum(d["my"] * d["lam0"][:, :, None], 0))
            dv_targets.append(c["cby"])
        cols.append(d)
    if dv_parts:
        tgt = np.concatenate(dv_targets)
        v_ext = v_ext.at[tgt].add(jnp.concatenate(dv_parts, 0))
        v_ext = v_ext.at[nb].set(0.0)
    return cols, v_ext


def _pseudo_row(d, j, px, py, pl, jx, mx, dinv, cfm, omega, wo):
    """Split impulse: the PGS update of row column j on the pseudo velocities (px, py)
    towards the position correction prhs; returns (px, py, new pseudo impulse)."""
    sc = d["sc"]
    pv = jnp.sum(jx * px, 1)
    if not wo:
        pv = pv + jnp.sum(d["jy"][j] * py, 1)
    pn = jnp.clip(pl + omega * (sc[j, :, _K["prhs"]] - pv - cfm * pl) * dinv,
                  sc[j, :, _K["plo"]], sc[j, :, _K["phi"]])
    dp = (pn - pl)[:, None]
    px = px + mx * dp
    if not wo:
        py = py + d["my"][j] * dp
    return px, py, pn


def _real_row(d, j, f, vx, vy, lcols, jx, mx, dinv, cfm, omega, wo):
    """The projected Gauss-Seidel update of row column j (thesis eqs. 3.81-3.84): the
    impulse change that brings J v to rhs (softened by cfm), over-relaxed by omega and
    projected onto [lo, hi], or onto +-mu lambda_n of the normal column f for a friction
    column (3.4.4); returns (vx, vy, new impulse)."""
    sc = d["sc"]
    l = lcols[j]
    jv = jnp.sum(jx * vx, 1)
    if not wo:
        jv = jv + jnp.sum(d["jy"][j] * vy, 1)
    dl = (sc[j, :, _K["rhs"]] - jv - cfm * l) * dinv
    if f >= 0:
        bound = sc[j, :, _K["mu"]] * lcols[f]
        lo, hi = -bound, bound
    else:
        lo, hi = sc[j, :, _K["lo"]], sc[j, :, _K["hi"]]
    ln = jnp.clip(l + omega * dl, lo, hi)
    dd = (ln - l)[:, None]
    vx = vx + mx * dd
    if not wo:
        vy = vy + d["my"][j] * dd
    return vx, vy, ln


def _colour_update(c, d, v_c, p_c, lam, plam, omega):
    """One pass over the columns of colour c (all its blocks at once); returns new v, p,
    lam, plam. plam None: no split-impulse rows in the solve."""
    vx = v_c[c["cbx"]]
    px = p_c[c["cbx"]]
    wo = c["world_only"]
    vy = None if wo else v_c[c["cby"]]
    py = None if wo else p_c[c["cby"]]
    sc = d["sc"]
    lcols = [lam[j] for j in range(c["ncol"])]
    pcols = [plam[j] for j in range(c["ncol"])] if plam is not None else None
    for j in range(c["ncol"]):
        jx = d["jx"][j]
        mx = d["mx"][j]
        dinv = d["dinv"][j]
        cfm = sc[j, :, _K["cfm"]]
        if c["split_col"][j]:
            px, py, pcols[j] = _pseudo_row(d, j, px, py, pcols[j], jx, mx, dinv, cfm, omega,
                                           wo)
        vx, vy, lcols[j] = _real_row(d, j, c["fcol"][j], vx, vy, lcols, jx, mx, dinv, cfm,
                                     omega, wo)
    if wo:
        v_c = jnp.concatenate([v_c, vx], 0)[c["wmap"]]
        p_c = jnp.concatenate([p_c, px], 0)[c["wmap"]] if plam is not None else p_c
    else:
        v_c = jnp.concatenate([v_c, vx, vy], 0)[c["wmap"]]
        if plam is not None:
            p_c = jnp.concatenate([p_c, px, py], 0)[c["wmap"]]
    return v_c, p_c, jnp.stack(lcols), (jnp.stack(pcols) if plam is not None else None)


def _sweep(plan, cols, omega, carry):
    """One PGS sweep: `_colour_update` of every colour in turn. carry = (v, p, impulses
    per colour, pseudo impulses per colour)."""
    split = plan.any_split
    v_c, p_c, lams, plams = carry
    new_l, new_p = [], []
    for k, (c, d) in enumerate(zip(plan.colours, cols)):
        v_c, p_c, ln, pn = _colour_update(c, d, v_c, p_c, lams[k],
                                          plams[k] if split else None, omega)
        new_l.append(ln)
        new_p.append(pn if split else plams[k])
    return v_c, p_c, tuple(new_l), tuple(new_p)


def _accelerated_sweep(k, carry, *, plan, cols, omega, momentum, nsweeps, moving,
                       sweep=_sweep):
    """Heavy-ball momentum between sweeps: the next sweep starts from
    x_k + beta (x_k - x_{k-1}), where x = (velocities, impulses). The velocities are
    linear in the impulses, so extrapolating both keeps them consistent; each row
    projects its impulse onto its bounds again when the sweep visits it. The fixed
    point is the PGS one (an LCP solution); the momentum carries corrections along
    the slowly converging directions (a heavy body supported through a chain of light
    parts), which plain Gauss-Seidel propagates one colour per sweep.

    The last sweep is a plain one (no extrapolation before it): an extrapolated start
    overshoots most where the solve is furthest from converged (a light hand or toe
    hit by the body's weight at an impact), and a single sweep after it did not take
    the overshoot back out. On the 32 drops of scripts/drop_report.py the worst
    joint-anchor gap went from 78 to 20 mm and the worst axis error from 20.5 to 6.9
    degrees (docs/design.md, "Solver: projected Gauss-Seidel"; docs/accuracy.md).

    carry = (x, the moving entries of the previous x); `moving`: the indices of the
    carry entries that move; `sweep`: `_sweep` (the forward program) or `_sweep_compact`
    (the same arithmetic as loops over columns, for derivatives)."""
    x, x_prev = carry
    b = jnp.where((k > 0) & (k < nsweeps - 1), momentum, 0.0)
    y = list(x)
    for i, prev in zip(moving, x_prev):
        y[i] = jax.tree_util.tree_map(
            lambda a, c: a + _bcast(b, a.ndim - b.ndim, lead=True) * (a - c), x[i], prev)
    return sweep(plan, cols, omega, tuple(y)), tuple(x[i] for i in moving)


def _initial_carry(plan, cols, v_ext):
    """The sweeps' start (x0, moving entries of x0) and the indices `moving` of the carry
    entries that move: (v, lam), plus the pseudo (p, plam) with split impulse."""
    lams = tuple(d["lam0"] for d in cols)
    plams = tuple(jnp.zeros_like(x) for x in lams)
    p_ext = jnp.zeros_like(v_ext)
    x0 = (v_ext, p_ext, lams, plams)
    moving = (0, 1, 2, 3) if plan.any_split else (0, 2)
    return (x0, tuple(x0[i] for i in moving)), moving


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _sweeps(topo, plan, cols, v_ext, omega, momentum):
    """`topo.nsweeps` accelerated sweeps from the warm-started velocities and impulses;
    returns the final velocities, pseudo velocities and impulses per colour.

    Derivatives (`_sweeps_jvp`) go through `_sweeps_compact`, the same arithmetic with
    loops over columns: the forward program (`_sweeps_jax`) is unchanged."""
    return _sweeps_jax(topo, plan, cols, v_ext, omega, momentum)


def _sweeps_jax(topo, plan, cols, v_ext, omega, momentum):
    """The pure-JAX sweeps: a `jax.lax.fori_loop` over the sweeps, `topo.sweep_unroll`
    sweeps per iteration, each sweep the unrolled columns of `_sweep`."""
    carry, moving = _initial_carry(plan, cols, v_ext)
    body = functools.partial(_accelerated_sweep, plan=plan, cols=cols, omega=omega,
                             momentum=momentum, nsweeps=topo.nsweeps, moving=moving)
    with jax.named_scope("sweeps"):
        (v_ext, p_ext, lams, _), _ = jax.lax.fori_loop(
            0, topo.nsweeps, body, carry,
            unroll=max(1, min(topo.sweep_unroll, topo.nsweeps)))
    return v_ext, p_ext, lams


def _sweeps_compact(topo, plan, cols, v_ext, omega, momentum):
    """`_sweeps` as two nested loops: a `jax.lax.scan` over the sweeps, in each sweep one
    `jax.lax.scan` over all columns of all colours in turn (`_sweep_compact`). The same
    row updates in the same order, so the same function as `_sweeps` (equal to float32
    round-off), but a program of one row update instead of one per column and sweep: its
    derivative compiles in seconds where the unrolled sweeps' took minutes
    (docs/performance.md, "Gradient compile time")."""
    flat = _flat_columns(plan, cols, v_ext.shape[0] - 1)
    lam = _to_flat(plan, tuple(d["lam0"] for d in cols), flat["nblk"])
    x0 = (v_ext, jnp.zeros_like(v_ext), lam, jnp.zeros_like(lam))
    moving = (0, 1, 2, 3) if plan.any_split else (0, 2)
    sweep = lambda plan_, flat_, omega_, x: _sweep_compact(plan_, flat_, omega_, x)
    body = functools.partial(_accelerated_sweep, plan=plan, cols=flat, omega=omega,
                             momentum=momentum, nsweeps=topo.nsweeps, moving=moving,
                             sweep=sweep)
    with jax.named_scope("sweeps_compact"):
        ((v_ext, p_ext, lam, _), _), _ = jax.lax.scan(
            lambda c, k: (body(k, c), None), (x0, tuple(x0[i] for i in moving)),
            jnp.arange(topo.nsweeps))
    return v_ext, p_ext, _from_flat(plan, lam)


@_sweeps.defjvp
def _sweeps_jvp(topo, plan, primals, tangents):
    """Forward-mode rule of `_sweeps` (reverse mode transposes it): values and tangents
    of `_sweeps_compact`. Under AD the sweeps are thus the compact loops, primal
    included (the unrolled primal alone took 20 s of the gradient's compile)."""
    return jax.jvp(functools.partial(_sweeps_compact, topo, plan), primals, tangents)


def _to_flat(plan, per_colour, nblk):
    """Per-colour arrays (ncol, nblk_c, ...) -> one (sum ncol, nblk, ...) array, the
    blocks padded with zeros to `nblk`."""
    pad = lambda a: jnp.pad(a, [(0, 0), (0, nblk - a.shape[1])] + [(0, 0)] * (a.ndim - 2))
    return jnp.concatenate([pad(a) for a in per_colour], 0)


def _from_flat(plan, a):
    """Inverse of `_to_flat`: the tuple of per-colour (ncol, nblk_c, ...) arrays."""
    out, j = [], 0
    for c in plan.colours:
        out.append(a[j:j + c["ncol"], :c["nblk"]])
        j += c["ncol"]
    return tuple(out)


def _flat_columns(plan, cols, nb):
    """The rows of every colour as one column-major sequence (sum ncol, nblk, ...), the
    blocks padded to the largest colour's: Jacobians, M^-1 J^T, inverse diagonal and
    scalar fields (zero on padding and for the world body of world-only colours), the
    bodies bx, by (padding: the static world nb, which a zero M^-1 J^T leaves at rest),
    the flat index of each friction column's normal column, and the column masks."""
    nblk = max(c["nblk"] for c in plan.colours)
    out = dict(nblk=nblk)
    for key in ("jx", "mx", "jy", "my"):
        out[key] = _to_flat(plan, tuple(
            jnp.zeros_like(d["jx"]) if d[key] is None else d[key] for d in cols), nblk)
    out["dinv"] = _to_flat(plan, tuple(d["dinv"] for d in cols), nblk)
    out["sc"] = _to_flat(plan, tuple(d["sc"] for d in cols), nblk)
    bx, by, f, isf, split, j0 = [], [], [], [], [], 0
    for c in plan.colours:
        pad = np.full(nblk - c["nblk"], nb, int)
        cby = np.full(c["nblk"], nb, int) if c["world_only"] else c["cby"]
        for j in range(c["ncol"]):
            bx.append(np.concatenate([c["cbx"], pad]))
            by.append(np.concatenate([cby, pad]))
            f.append(j0 + max(c["fcol"][j], 0))
            isf.append(c["fcol"][j] >= 0)
            split.append(c["split_col"][j])
        j0 += c["ncol"]
    out.update(bx=jnp.asarray(np.stack(bx)), by=jnp.asarray(np.stack(by)),
               j=jnp.arange(j0), f=jnp.asarray(np.asarray(f)),
               isf=jnp.asarray(np.asarray(isf)), split=jnp.asarray(np.asarray(split)))
    return out


def _sweep_compact(plan, flat, omega, carry):
    """One sweep as a `jax.lax.scan` over the columns of `_flat_columns`: per column the
    bodies' velocities are gathered, the column's row of every block updated (the
    arithmetic of `_pseudo_row` and `_real_row`; a friction column bounded by its normal
    column's current impulse, a dynamic index into the carried impulses) and the
    velocity changes added back (a scatter-add: the padding's and the world's changes
    are zero, so repeated indices add nothing). Blocks of a colour share no dynamic
    body, so reading and updating per column equals `_colour_update`'s per colour.
    carry = (v, p, lam, plam), lam (sum ncol, nblk, *bs) in the flat layout."""
    split = plan.any_split
    xs = {k: v for k, v in flat.items() if k != "nblk"}

    def column(carry, x):
        v, p, lam, plam = carry
        sc = x["sc"]
        cfm = sc[:, _K["cfm"]]
        j = x["j"]
        if split:
            pl = plam[j]
            pv = jnp.sum(x["jx"] * p[x["bx"]], 1) + jnp.sum(x["jy"] * p[x["by"]], 1)
            pn = jnp.clip(pl + omega * (sc[:, _K["prhs"]] - pv - cfm * pl) * x["dinv"],
                          sc[:, _K["plo"]], sc[:, _K["phi"]])
            pn = jnp.where(x["split"], pn, pl)
            dp = (pn - pl)[:, None]
            p = p.at[x["bx"]].add(x["mx"] * dp).at[x["by"]].add(x["my"] * dp)
            plam = plam.at[j].set(pn)
        l = lam[j]
        vx, vy = v[x["bx"]], v[x["by"]]
        jv = jnp.sum(x["jx"] * vx, 1) + jnp.sum(x["jy"] * vy, 1)
        dl = (sc[:, _K["rhs"]] - jv - cfm * l) * x["dinv"]
        bound = sc[:, _K["mu"]] * lam[x["f"]]
        lo = jnp.where(x["isf"], -bound, sc[:, _K["lo"]])
        hi = jnp.where(x["isf"], bound, sc[:, _K["hi"]])
        ln = jnp.clip(l + omega * dl, lo, hi)
        dd = (ln - l)[:, None]
        v = v.at[x["bx"]].add(x["mx"] * dd).at[x["by"]].add(x["my"] * dd)
        return (v, p, lam.at[j].set(ln), plam), None

    out, _ = jax.lax.scan(column, carry, xs)
    return out


def _flat_impulses(plan, lams, bs):
    """The impulses (R, *bs) in the flat row order: one gather from the colour-major
    vector."""
    lam_all = jnp.concatenate([l.reshape((-1,) + bs) for l in lams], 0)
    return lam_all[plan.flat_pos]


def _residual(topo, plan, cols, lams, v_ext):
    """LCP residual with the final velocities (projected on the active bounds, thesis
    eqs. 3.81-3.84), per colour: (max, rms) over the rows, each (*bs)."""
    bs = v_ext.shape[2:]
    dtype = v_ext.dtype
    sq = jnp.zeros(bs, dtype)
    mx_ = jnp.zeros(bs, dtype)
    for c, d, l in zip(plan.colours, cols, lams):
        sc = d["sc"]
        jv = jnp.sum(d["jx"] * v_ext[c["cbx"]][None], 2)
        if not c["world_only"]:
            jv = jv + jnp.sum(d["jy"] * v_ext[c["cby"]][None], 2)
        res = jv + sc[:, :, _K["cfm"]] * l - sc[:, :, _K["rhs"]]
        lo, hi = sc[:, :, _K["lo"]], sc[:, :, _K["hi"]]
        fcol = np.asarray(c["fcol"])
        if np.any(fcol >= 0):
            isf = _bcast(jnp.asarray(fcol >= 0), res.ndim)
            bound = sc[:, :, _K["mu"]] * l[np.maximum(fcol, 0)]
            lo = jnp.where(isf, -bound, lo)
            hi = jnp.where(isf, bound, hi)
        tol = 1e-7
        at_lo = l <= lo + tol
        at_hi = l >= hi - tol
        viol = jnp.where(at_lo & at_hi, 0.0,
                         jnp.where(at_lo, jnp.minimum(res, 0.0),
                                   jnp.where(at_hi, jnp.maximum(res, 0.0), res)))
        real = _bcast(jnp.asarray(c["rows"] < topo.nrows), viol.ndim)
        viol = jnp.where(real, viol, 0.0)
        mx_ = jnp.maximum(mx_, jnp.max(jnp.abs(viol), (0, 1)))
        sq = sq + jnp.sum(viol * viol, (0, 1))
    return mx_, jnp.sqrt(sq / max(topo.nrows, 1))
