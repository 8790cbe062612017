"""Exploration noise from seeds: the one place where ``(run_seed, update, rollout)`` becomes ``ε``.

Learner and workers both call :func:`rollout_noise`; only seeds travel on the wire, never noise.
The stream is ``numpy.random.SeedSequence([run_seed, update, index])`` → ``PCG64`` → standard
normals, so any process with numpy ≥ 1.17 regenerates it bit for bit. The global RNG is never used.

Noise modes (SPEC §1):

- ``step``: a fresh draw for every time step (Table I as written);
- ``rollout``: one draw per rollout, held for all steps (PI^BB style);
- ``basis``: one draw per kernel, applied only while that kernel is the most active one
  (Schaal's default; the smoothest exploration).
"""

from __future__ import annotations

import numpy as np

NOISE_MODES = ("step", "rollout", "basis")
EVAL_INDEX = -1  # the noiseless evaluation rollout of an update


def rollout_rng(run_seed: int, update: int, index: int) -> np.random.Generator:
    """The generator of one rollout; independent streams for every ``(run_seed, update, index)``."""
    for name, v in (("run_seed", run_seed), ("update", update), ("index", index)):
        if not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"{name} must be a non-negative integer, got {v!r}")
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(run_seed), int(update), int(index)])))


def standard_noise(
    run_seed: int, update: int, index: int, *, n_steps: int, n_dof: int, n_basis: int, mode: str,
    active: np.ndarray | None = None,
) -> np.ndarray:
    """Unit-variance noise ``(N,D,B)`` of one rollout.

    ``active (N,)`` is the index of the most active kernel at each step (needed for ``basis`` mode).
    """
    rng = rollout_rng(run_seed, update, index)
    if mode == "step":
        return rng.standard_normal((n_steps, n_dof, n_basis))
    if mode == "rollout":
        z = rng.standard_normal((n_dof, n_basis))
        return np.broadcast_to(z, (n_steps, n_dof, n_basis)).copy()
    if mode == "basis":
        if active is None or np.shape(active) != (n_steps,):
            raise ValueError("basis noise needs the most active kernel per step, shape (N,)")
        z = rng.standard_normal((n_dof, n_basis))
        mask = np.zeros((n_steps, 1, n_basis))
        mask[np.arange(n_steps), 0, np.asarray(active)] = 1.0
        return mask * z[None]
    raise ValueError(f"unknown noise mode {mode!r}; known: {', '.join(NOISE_MODES)}")


def rollout_noise(
    run_seed: int, update: int, index: int, *, sigma: np.ndarray, n_steps: int, n_basis: int, mode: str,
    active: np.ndarray | None = None, cov_factor: np.ndarray | None = None,
) -> np.ndarray:
    """Noise ``ε (N,D,B)`` of one rollout, scaled per DOF by ``sigma (D,)``.

    ``cov_factor (D,B,B)`` (optional) correlates the kernels of each DOF: ``ε_{t,d} = σ_d L_d z_{t,d}``.
    ``index == EVAL_INDEX`` is the noiseless evaluation rollout and gives zeros.
    """
    sigma = np.asarray(sigma, dtype=float)
    if sigma.ndim != 1:
        raise ValueError(f"sigma must be (D,), got shape {sigma.shape}")
    n_dof = sigma.shape[0]
    if index == EVAL_INDEX:
        return np.zeros((n_steps, n_dof, n_basis))
    z = standard_noise(run_seed, update, index, n_steps=n_steps, n_dof=n_dof, n_basis=n_basis, mode=mode, active=active)
    if cov_factor is not None:
        L = np.asarray(cov_factor, dtype=float)
        if L.shape != (n_dof, n_basis, n_basis):
            raise ValueError(f"cov_factor must be (D,B,B)=({n_dof},{n_basis},{n_basis}), got {L.shape}")
        z = np.sum(L[None] * z[:, :, None, :], axis=-1)  # (N,D,B): L_d z_{t,d}, row-wise sums
    return z * sigma[None, :, None]


def batch_noise(
    run_seed: int, update: int, indices, *, sigma: np.ndarray, n_steps: int, n_basis: int, mode: str,
    active: np.ndarray | None = None, cov_factor: np.ndarray | None = None,
) -> np.ndarray:
    """Stacked :func:`rollout_noise` for several rollout indices → ``(K,N,D,B)``."""
    return np.stack([
        rollout_noise(run_seed, update, int(i), sigma=sigma, n_steps=n_steps, n_basis=n_basis, mode=mode,
                      active=active, cov_factor=cov_factor)
        for i in indices
    ]) if len(indices) else np.zeros((0, n_steps, len(sigma), n_basis))
