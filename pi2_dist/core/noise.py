"""Exploration noise from seeds: the one place where ``(run_seed, update, rollout)`` becomes ``ε``.

Learner and workers both call :func:`rollout_noise`; only seeds travel on the wire, never noise.
The stream is ``numpy.random.SeedSequence([run_seed, update, index])`` → ``PCG64`` → standard
normals, so any process with numpy ≥ 1.17 regenerates it bit for bit. The global RNG is never used.

Noise modes:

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


# --- fast seeding: numpy's SeedSequence([run_seed, update, index]) for many indices at once ---------
# The constants and steps of numpy.random.SeedSequence (numpy/random/bit_generator.pyx), on uint32
# arrays over the rollouts instead of one Python-level hash per rollout. rollout_rng() is the
# reference; the tests check the generators' states and streams are identical.
_INIT_A, _MULT_A, _INIT_B, _MULT_B = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
_MIX_L, _MIX_R, _XSHIFT, _POOL = 0xCA01F9DD, 0x4973F715, 16, 4
_M32 = 0xFFFFFFFF


def _words(v: int) -> list[int]:
    """A non-negative int as SeedSequence's little-endian uint32 words (0 is one word)."""
    out = [v & _M32]
    v >>= 32
    while v:
        out.append(v & _M32)
        v >>= 32
    return out


def seed_states(run_seed: int, update: int, indices) -> np.ndarray:
    """``SeedSequence([run_seed, update, i]).generate_state(4, np.uint64)`` for every ``i`` → ``(K,4)`` uint64."""
    idx = np.asarray(indices, dtype=np.int64).reshape(-1)
    if idx.size and (idx.min() < 0 or idx.max() > _M32):
        raise ValueError("rollout indices for seeding must be in [0, 2**32)")
    K = idx.size
    ent = [np.full(K, w, np.uint32) for w in _words(int(run_seed)) + _words(int(update))] + [idx.astype(np.uint32)]
    h = _INIT_A  # the hash constant is data independent: plain Python ints, masked to 32 bits

    def hashmix(value):
        nonlocal h
        value = value ^ np.uint32(h)
        h = (h * _MULT_A) & _M32
        value = value * np.uint32(h)
        return value ^ (value >> 16)

    def mix(x, y):
        r = x * np.uint32(_MIX_L) - y * np.uint32(_MIX_R)
        return r ^ (r >> 16)

    with np.errstate(over="ignore"):
        zero = np.zeros(K, np.uint32)
        pool = [hashmix(ent[i] if i < len(ent) else zero) for i in range(_POOL)]
        for src in range(_POOL):
            for dst in range(_POOL):
                if src != dst:
                    pool[dst] = mix(pool[dst], hashmix(pool[src]))
        for src in range(_POOL, len(ent)):
            for dst in range(_POOL):
                pool[dst] = mix(pool[dst], hashmix(ent[src]))
        hb = _INIT_B
        state = np.empty((K, 8), np.uint32)
        for dst in range(8):
            v = pool[dst % _POOL] ^ np.uint32(hb)
            hb = (hb * _MULT_B) & _M32
            v = v * np.uint32(hb)
            state[:, dst] = v ^ (v >> 16)
    return state.astype("<u4").view("<u8").astype(np.uint64)


class _FixedSeed(np.random.bit_generator.ISeedSequence):
    """A seed sequence whose state is already known (one row of :func:`seed_states`)."""

    __slots__ = ("state",)

    def __init__(self, state: np.ndarray) -> None:
        self.state = state

    def generate_state(self, n_words, dtype=np.uint32):
        if n_words != 4 or np.dtype(dtype) != np.uint64:  # not what PCG64 asks for: never used
            raise ValueError("_FixedSeed only serves PCG64's 4 uint64 words")
        return self.state


def batch_rngs(run_seed: int, update: int, indices) -> list[np.random.Generator]:
    """``[rollout_rng(run_seed, update, i) for i in indices]``, identical generators, seeded in one pass."""
    for name, v in (("run_seed", run_seed), ("update", update)):
        if not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"{name} must be a non-negative integer, got {v!r}")
    if len(indices) < 16:  # ~170 array operations do not pay off for a few rollouts: the reference
        return [rollout_rng(run_seed, update, int(i)) for i in indices]
    st = seed_states(run_seed, update, indices)
    return [np.random.Generator(np.random.PCG64(_FixedSeed(st[k]))) for k in range(len(st))]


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
    active: np.ndarray | None = None, cov_factor: np.ndarray | None = None, out: np.ndarray | None = None,
) -> np.ndarray:
    """Stacked :func:`rollout_noise` for several rollout indices → ``(K,N,D,B)``, bit for bit.

    Fast path (``step`` and ``rollout`` modes without ``cov_factor``): each rollout's draw is scaled
    and written once into the preallocated result (``out``, if given, of shape ``(K,N,D,B)``). The
    other cases go through :func:`batch_noise_reference`, which the tests also hold the fast path to.
    """
    sigma = np.asarray(sigma, dtype=float)
    if cov_factor is not None or mode not in ("step", "rollout") or sigma.ndim != 1:
        res = batch_noise_reference(run_seed, update, indices, sigma=sigma, n_steps=n_steps, n_basis=n_basis,
                                    mode=mode, active=active, cov_factor=cov_factor)
        if out is not None:
            out[...] = res
            return out
        return res
    n_dof = sigma.shape[0]
    shape = (len(indices), n_steps, n_dof, n_basis)
    if out is None:
        out = np.empty(shape)
    elif out.shape != shape:
        raise ValueError(f"out must have shape {shape}, got {out.shape}")
    idx = [int(i) for i in indices]
    if any(i < EVAL_INDEX for i in idx):
        raise ValueError(f"index must be a non-negative integer, got {min(idx)!r}")
    noisy = [r for r, i in enumerate(idx) if i != EVAL_INDEX]
    rngs = batch_rngs(run_seed, update, [idx[r] for r in noisy])
    for r, i in enumerate(idx):
        if i == EVAL_INDEX:
            out[r] = 0.0
    if mode == "step":
        for r, rng in zip(noisy, rngs):
            np.multiply(rng.standard_normal((n_steps, n_dof, n_basis)), sigma[None, :, None], out=out[r])
    elif noisy:  # one draw held over the rollout: the draws scaled in one product, then broadcast over N
        z = np.stack([rng.standard_normal((n_dof, n_basis)) for rng in rngs])
        z *= sigma[None, :, None]
        out[noisy] = z[:, None]
    return out


def batch_noise_reference(
    run_seed: int, update: int, indices, *, sigma: np.ndarray, n_steps: int, n_basis: int, mode: str,
    active: np.ndarray | None = None, cov_factor: np.ndarray | None = None,
) -> np.ndarray:
    """Stacked :func:`rollout_noise` for several rollout indices → ``(K,N,D,B)``, one rollout at a time.

    Product code: :func:`batch_noise` runs it for ``basis`` mode and correlated noise (``cov_factor``),
    which its fast path does not cover; for the other modes it is the reference the tests hold the
    fast path to, bit for bit.
    """
    return np.stack([
        rollout_noise(run_seed, update, int(i), sigma=sigma, n_steps=n_steps, n_basis=n_basis, mode=mode,
                      active=active, cov_factor=cov_factor)
        for i in indices
    ]) if len(indices) else np.zeros((0, n_steps, len(sigma), n_basis))
