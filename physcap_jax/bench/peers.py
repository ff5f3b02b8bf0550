"""Throughput of peer physics engines on a reference model, for `physcap bench sim`.

Each benchmark loads an MJCF file and reports simulation steps per second of wall time, so that
our simulator can be compared with MuJoCo C (one thread, and many worlds on all cores) and with
MJX in the same run. Every function returns a dict with ``per_s`` (world-steps per second),
``compile_s`` (0.0 where nothing is compiled) and ``reference`` (``"<engine> <xml basename>"``).
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import mujoco
import numpy as np

__all__ = ["has_batch_api", "load_model", "mjx_batch", "mujoco_batch", "mujoco_single_thread",
           "perturbed_qpos", "reference_model_path"]

_RESET_EVERY = 1000  # single-thread steps between resets, so a fallen body does not dominate
_WARMUP_STEPS = 100
_QPOS_NOISE = 0.01  # rad or m added to hinge and slide joints of each batched world
_BATCH_METHODS = ("auto", "batch", "threadpool")


def reference_model_path(name: str = "humanoid_floorall.xml") -> Path:
    """Locate a reference model in the shared data folder.

    The folder is ``$PHYSCAP_SHARED/data/reference_models`` when the environment variable
    ``PHYSCAP_SHARED`` is set, else ``../shared/data/reference_models`` relative to the repository
    root (the parent of the ``physcap_jax`` package directory).

    Args:
        name: File name of the model inside the reference-model folder.

    Returns:
        The absolute path of the model file.

    Raises:
        FileNotFoundError: If the file does not exist there.
    """
    from physcap_jax.io.shared import shared_dir

    path = shared_dir() / "data" / "reference_models" / name
    if not path.is_file():
        raise FileNotFoundError(
            f"reference model {name!r} not found at {path}; set PHYSCAP_SHARED to the shared "
            "folder that holds data/reference_models/"
        )
    return path


def mujoco_single_thread(xml_path: str, steps: int = 5000, dt: float | None = None) -> dict:
    """Measure MuJoCo C stepping one world on the calling thread.

    The world starts from the model's reset state and is reset every 1000 steps inside the timed
    loop, after a short untimed warm-up.

    Args:
        xml_path: MJCF file of the model.
        steps: Number of timed ``mj_step`` calls.
        dt: Time step in seconds; None keeps the model's own.

    Returns:
        ``{"per_s", "compile_s", "reference"}``.
    """
    model = load_model(xml_path, dt)
    data = mujoco.MjData(model)
    for _ in range(_WARMUP_STEPS):
        mujoco.mj_step(model, data)
    start = time.perf_counter()
    for i in range(steps):
        if i % _RESET_EVERY == 0:
            mujoco.mj_resetData(model, data)
        mujoco.mj_step(model, data)
    elapsed = time.perf_counter() - start
    return {
        "per_s": steps / elapsed,
        "compile_s": 0.0,
        "reference": f"mujoco-c-1thread {Path(xml_path).name}",
    }


def mujoco_batch(
    xml_path: str,
    nworld: int = 1024,
    steps: int = 100,
    nthread: int | None = None,
    dt: float | None = None,
    method: str = "auto",
) -> dict:
    """Measure MuJoCo C stepping many worlds on a pool of threads.

    Each world starts from the model's default state with slightly perturbed joint angles and is
    stepped ``steps`` times. ``"batch"`` uses MuJoCo's batched API (``mujoco.batch.Batch``,
    MuJoCo >= 4); ``"threadpool"`` splits the worlds into one chunk per thread of a Python
    ``ThreadPoolExecutor`` whose threads call ``mujoco.mj_step``, which releases the GIL.
    ``"auto"`` picks ``"batch"`` when this MuJoCo has it.

    Args:
        xml_path: MJCF file of the model.
        nworld: Number of independent worlds.
        steps: Number of timed steps of every world.
        nthread: Number of threads; None uses ``os.cpu_count()``.
        dt: Time step in seconds; None keeps the model's own.
        method: One of ``"auto"``, ``"batch"`` and ``"threadpool"``.

    Returns:
        ``{"per_s", "compile_s", "reference", "method", "nthread"}``, where ``per_s`` counts
        ``nworld * steps`` world-steps.

    Raises:
        ValueError: If ``method`` is unknown, or is ``"batch"`` on a MuJoCo without that API.
    """
    if method not in _BATCH_METHODS:
        raise ValueError(f"method must be one of {_BATCH_METHODS}, got {method!r}")
    has_batch = has_batch_api()
    if method == "batch" and not has_batch:
        raise ValueError(f"mujoco {mujoco.__version__} has no mujoco.batch API")
    if method == "auto":
        method = "batch" if has_batch else "threadpool"
    nthread = nthread or os.cpu_count() or 1
    model = load_model(xml_path, dt)
    qpos = perturbed_qpos(model, nworld)
    run = _batch_api if method == "batch" else _thread_pool
    elapsed = run(model, qpos, steps, nthread)
    return {
        "per_s": nworld * steps / elapsed,
        "compile_s": 0.0,
        "reference": f"mujoco-c-batch{nworld} {Path(xml_path).name}",
        "method": method,
        "nthread": nthread,
    }


def mjx_batch(xml_path: str, batch: int = 1024, steps: int = 100, dt: float | None = None,
              compiler_options: dict | None = None) -> dict:
    """Measure MJX stepping a batch of worlds with ``jax.vmap`` on JAX's default device.

    The rollout is a jitted ``jax.lax.fori_loop`` over ``jax.vmap(mjx.step)``, from the same
    perturbed initial states as :func:`mujoco_batch`. Compilation (lower and compile) is timed
    on its own; the compiled rollout then runs once untimed and once timed.

    Args:
        xml_path: MJCF file of the model.
        batch: Number of worlds in the vmapped batch.
        steps: Number of steps of every world.
        dt: Time step in seconds; None keeps the model's own.
        compiler_options: XLA options for ``jax.jit`` (None: XLA's defaults).

    Returns:
        ``{"per_s", "compile_s", "reference"}``, where ``per_s`` counts ``batch * steps``
        world-steps.
    """
    # imported here: JAX and MJX take seconds to import and only this benchmark needs them
    import jax

    # MJX prints "Failed to import warp" to stdout when warp is absent; keep stdout for results
    with contextlib.redirect_stdout(sys.stderr):
        from mujoco import mjx

    model = load_model(xml_path, dt)
    mx = mjx.put_model(model)
    dx = mjx.make_data(mx)
    qpos = jax.numpy.asarray(perturbed_qpos(model, batch), dtype=dx.qpos.dtype)
    d0 = jax.vmap(lambda q: dx.replace(qpos=q))(qpos)
    step = jax.vmap(mjx.step, in_axes=(None, 0))

    def rollout(m, d):
        return jax.lax.fori_loop(0, steps, lambda _, d: step(m, d), d)

    start = time.perf_counter()
    compiled = jax.jit(rollout, compiler_options=compiler_options or None).lower(mx, d0).compile()
    compile_s = time.perf_counter() - start
    jax.block_until_ready(compiled(mx, d0))
    start = time.perf_counter()
    jax.block_until_ready(compiled(mx, d0))
    elapsed = time.perf_counter() - start
    return {
        "per_s": batch * steps / elapsed,
        "compile_s": compile_s,
        "reference": f"mjx-{jax.default_backend()}-batch{batch} {Path(xml_path).name}",
    }


def load_model(xml_path: str, dt: float | None) -> mujoco.MjModel:
    """Load an MJCF model, with its time step replaced by ``dt`` unless None."""
    model = mujoco.MjModel.from_xml_path(str(xml_path))
    if dt is not None:
        model.opt.timestep = dt
    return model


def has_batch_api() -> bool:
    """Whether this MuJoCo has the batched simulation API ``mujoco.batch``."""
    try:
        from mujoco import batch  # noqa: F401
    except ImportError:
        return False
    return True


def perturbed_qpos(model: mujoco.MjModel, n: int, seed: int = 0) -> np.ndarray:
    """Return ``(n, nq)`` copies of ``qpos0`` with Gaussian noise on hinge and slide joints."""
    qpos = np.tile(model.qpos0, (n, 1))
    scalar = np.isin(model.jnt_type, (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE))
    adr = model.jnt_qposadr[scalar]
    qpos[:, adr] += _QPOS_NOISE * np.random.default_rng(seed).standard_normal((n, adr.size))
    return qpos


def _batch_api(model: mujoco.MjModel, qpos: np.ndarray, steps: int, nthread: int) -> float:
    """Step worlds starting at ``qpos`` with ``mujoco.batch.Batch``; return the timed seconds."""
    from mujoco import batch as mj_batch

    sims = mj_batch.Batch(model, nsim=len(qpos), nthread=nthread)
    sims.qpos[:] = qpos
    initial = sims.state.copy()
    sims.step()  # warm-up: thread start and first-touch allocation
    sims.state[:] = initial
    start = time.perf_counter()
    sims.step(nstep=steps)
    return time.perf_counter() - start


def _thread_pool(model: mujoco.MjModel, qpos: np.ndarray, steps: int, nthread: int) -> float:
    """Step worlds starting at ``qpos`` on a ``ThreadPoolExecutor``; return the timed seconds."""
    datas = [mujoco.MjData(model) for _ in qpos]

    def reset() -> None:
        for data, q in zip(datas, qpos, strict=True):
            mujoco.mj_resetData(model, data)
            data.qpos[:] = q

    def run(chunk: list[mujoco.MjData], nstep: int) -> None:
        for data in chunk:
            for _ in range(nstep):
                mujoco.mj_step(model, data)

    chunks = [datas[i::nthread] for i in range(nthread)]
    with ThreadPoolExecutor(max_workers=nthread) as pool:
        reset()
        list(pool.map(run, chunks, [1] * nthread))  # warm-up: thread start, first-touch memory
        reset()
        start = time.perf_counter()
        list(pool.map(run, chunks, [steps] * nthread))
        return time.perf_counter() - start
