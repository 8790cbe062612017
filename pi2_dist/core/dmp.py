"""Multi-DOF Dynamic Movement Primitives (Ijspeert/Schaal), the policy class PI² improves.

Conventions, pinned, per DOF with time constant ``τ``::

    τ ż = α_z (β_z (goal − y) − z) + f        τ ẏ = z        τ ẋ = −α_x x,  x(0) = 1
    f_t = g_tᵀ θ,   g_t = ψ(x_t) x_t / Σ_m ψ_m(x_t),   ψ_m(x) = exp(−½ D_m (x − c_m)²)

- ``τ = 2 T`` for a movement of duration ``T``: the authors' MATLAB code runs its DMPs with the
  rate ``0.5/T``. The phase then ends at ``x(T) = e^{−α_x/2} ≈ 0.016`` and the forcing is still
  ~8 % of its start at 300 ms of a 0.5 s movement (with ``τ = T`` it would be 0.7 %: the forcing
  would be gone before the via-point). The position is within ~1.4 % of the goal at ``T`` and converges after it.
- ``f`` is *not* multiplied by ``(goal − y0)`` (that slows the high-DOF arms).
- ``α_z = 25``, ``β_z = α_z/4``, ``α_x = α_z/3``; ``B`` kernels with centers evenly spaced in time
  over ``[0, T]`` (``c_m = exp(−α_x t_m/τ)``) and widths ``D_m = (0.55 Δc_m)⁻²``.
- Semi-implicit Euler at ``dt``: step ``t`` uses the phase and state at time ``t·dt``, and the
  outputs ``y[t], yd[t], ydd[t]`` are the state at time ``(t+1)·dt``.

θ is ``(D,B)``; :meth:`DMP.flatten`/:meth:`DMP.unflatten` give the flat vector behind it.
"""

from __future__ import annotations

import copy
import os
from dataclasses import dataclass
from typing import ClassVar

import numpy as np


def _key(v) -> float | tuple:
    """A hashable snapshot of a coefficient (a float, or an array's shape and bytes)."""
    if isinstance(v, float):
        return v
    a = np.asarray(v, dtype=float)
    return (a.shape, a.tobytes())


@dataclass(frozen=True)
class Trajectory:
    """DMP outputs, each ``(K,N,D)``: position, velocity, acceleration at times ``(t+1)·dt``."""

    y: np.ndarray
    yd: np.ndarray
    ydd: np.ndarray


class DMP:
    #: :meth:`integrate` uses its fast path (a precomputed linear map); ``PI2_DMP_REFERENCE=1`` in the
    #: environment at import turns it off (the step-by-step loop, bit-identical on every CPU).
    fast_path: ClassVar[bool] = os.environ.get("PI2_DMP_REFERENCE", "").strip() in ("", "0")

    def __init__(
        self,
        y0,
        goal,
        *,
        n_basis: int = 10,
        duration: float = 0.5,
        dt: float = 0.01,
        alpha_z: float = 25.0,
        beta_z: float | None = None,
        alpha_x: float | None = None,
        tau: float | None = None,
    ) -> None:
        self.y0 = np.atleast_1d(np.asarray(y0, dtype=float))
        self.goal = np.atleast_1d(np.asarray(goal, dtype=float))
        if self.y0.shape != self.goal.shape or self.y0.ndim != 1:
            raise ValueError(f"y0 and goal must be (D,) of equal shape, got {self.y0.shape} and {self.goal.shape}")
        if n_basis < 2:
            raise ValueError("a DMP needs at least 2 basis functions")
        if duration <= 0 or dt <= 0:
            raise ValueError("duration and dt must be positive")
        self.n_dof = self.y0.shape[0]
        self.n_basis = int(n_basis)
        self.duration = float(duration)
        self.dt = float(dt)
        self.n_steps = int(round(duration / dt))
        self.alpha_z = float(alpha_z)
        self.beta_z = float(alpha_z / 4 if beta_z is None else beta_z)
        self.alpha_x = float(alpha_z / 3 if alpha_x is None else alpha_x)
        self.tau = float(2.0 * duration if tau is None else tau)
        t_c = np.linspace(0.0, self.duration, self.n_basis)
        self.centers = np.exp(-self.alpha_x * t_c / self.tau)
        dc = np.diff(self.centers)
        dc = np.append(dc, dc[-1])
        self.widths = (0.55 * dc) ** -2
        self.g, self.w = self.basis(self.n_steps)

    # --- basis -------------------------------------------------------------------------------
    def phase(self, n_steps: int) -> np.ndarray:
        """Canonical state ``x_t`` at the start of each step, ``(n_steps,)`` (Euler, like the DMP)."""
        x = np.empty(n_steps)
        xt = 1.0
        for t in range(n_steps):
            x[t] = xt
            xt = xt - self.alpha_x * xt / self.tau * self.dt
        return x

    def basis(self, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
        """``g (N,B)`` the phase-scaled normalized kernels and ``w (N,B)`` the raw activations ψ."""
        x = self.phase(n_steps)
        psi = np.exp(-0.5 * self.widths[None, :] * (x[:, None] - self.centers[None, :]) ** 2)
        g = psi * x[:, None] / np.sum(psi, axis=1, keepdims=True)
        return g, psi

    @property
    def most_active(self) -> np.ndarray:
        """Index of the most active kernel at each step, ``(N,)`` (for basis noise)."""
        return np.argmax(self.w, axis=1)

    # --- θ as a flat vector ------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return (self.n_dof, self.n_basis)

    def flatten(self, theta: np.ndarray) -> np.ndarray:
        return np.asarray(theta, dtype=float).reshape(self.n_dof * self.n_basis)

    def unflatten(self, flat: np.ndarray) -> np.ndarray:
        flat = np.asarray(flat, dtype=float)
        if flat.size != self.n_dof * self.n_basis:
            raise ValueError(f"expected {self.n_dof * self.n_basis} parameters, got {flat.size}")
        return flat.reshape(self.n_dof, self.n_basis)

    # --- integration -------------------------------------------------------------------------
    def forcing(self, params: np.ndarray) -> np.ndarray:
        """``f (K,N,D)`` from ``params`` ``(D,B)``, ``(K,D,B)`` or per-step ``(K,N,D,B)``."""
        p = np.asarray(params, dtype=float)
        D, B, N = self.n_dof, self.n_basis, self.n_steps
        if p.shape == (D, B):
            p = p[None, None]
        elif p.ndim == 3 and p.shape[1:] == (D, B):
            p = p[:, None]
        elif not (p.ndim == 4 and p.shape[1:] == (N, D, B)):
            raise ValueError(f"params must be (D,B), (K,D,B) or (K,N,D,B) with D={D}, B={B}, N={N}; got {p.shape}")
        # Row-wise sum over the contiguous kernel axis: the result of one rollout does not depend
        # on how many others share its batch (bitwise).
        return np.sum(np.ascontiguousarray(p * self.g[None, :, None, :]), axis=-1)

    def integrate(self, f: np.ndarray, n_steps: int | None = None) -> Trajectory:
        """Integrate the transformation system driven by forcing ``f (K,N,D)``.

        With ``n_steps > N`` the system runs on with zero forcing (to check convergence).

        Fast path of :meth:`integrate_reference` (agrees to ~1e-15 relative). The system is linear
        and time-invariant with ``z(0) = 0``, so every output is an affine map of the forcing:
        ``y = M_y f + y_free`` per DOF, likewise ``yd``, ``ydd``, with ``M (3,n,N)`` the responses
        to unit impulses of ``f`` and ``*_free (3,n,D)`` the trajectory with zero forcing, both
        computed once by the reference loop (:meth:`linear_map`). Applied as one fixed-shape
        ``(n,N) @ (N,D_g)`` product per rollout and output (``D_g``: the DOFs sharing ``α_z, β_z``),
        so a rollout's result does not depend on how many others share its batch (bitwise), and
        ``f = 0`` gives the reference's zero-forcing trajectory exactly. A non-finite ``f`` at one
        step makes every output step of that rollout and DOF non-finite (the reference: from that
        step on); the same rollouts come out non-finite.

        The product runs in BLAS: the same bits in every process on one kind of machine (tested
        with 1 and 2 OpenBLAS threads), but OpenBLAS picks its kernel per CPU family, so machines
        of different families (e.g. AVX2 vs AVX-512) can differ in the last bits of a rollout;
        the reference loop is elementwise IEEE arithmetic and the same everywhere: a fleet of
        mixed CPU families that needs bit-identical curves sets ``PI2_DMP_REFERENCE=1`` in every
        process (learner's in-process runs and workers alike), which makes this the reference.
        """
        if not self.fast_path:
            return self.integrate_reference(f, n_steps)
        f = np.asarray(f, dtype=float)
        K, N, D = f.shape
        n = N if n_steps is None else int(n_steps)
        maps, free = self.linear_map(n, N)
        nf = min(N, n)  # forcing beyond the last output step has no effect
        f = np.ascontiguousarray(f[:, :nf])
        out = np.empty((3, K, n, D))
        for idx, m in maps:
            if idx is None:  # every DOF shares the coefficients: one product per rollout and output
                np.matmul(m[None], f[:, None], out=out.transpose(1, 0, 2, 3))
            else:
                out[..., idx] = np.matmul(m[None], np.ascontiguousarray(f[..., idx])[:, None]).transpose(1, 0, 2, 3)
        out += free[:, None]
        return Trajectory(out[0], out[1], out[2])

    def linear_map(self, n_steps: int, n_forcing: int | None = None
                   ) -> tuple[list[tuple[np.ndarray | None, np.ndarray]], np.ndarray]:
        """The affine map behind :meth:`integrate` for ``n_steps`` outputs of ``n_forcing`` (default
        ``N``) forcing steps: ``([(dofs, M (3,n,n_forcing)), ...], free (3,n,D))``, ``dofs`` an index
        array of the DOFs sharing ``M`` or ``None`` for all. Cached; recomputed if the coefficients,
        goal or start change."""
        n = int(n_steps)
        nf = min(self.n_steps if n_forcing is None else int(n_forcing), n)
        key = (n, nf, _key(self.alpha_z), _key(self.beta_z), _key(self.tau), _key(self.dt), _key(self.goal),
               _key(self.y0))
        cache = self.__dict__.setdefault("_linear_maps", {})
        hit = cache.get(key)
        if hit is not None:
            return hit
        az = np.broadcast_to(np.asarray(self.alpha_z, dtype=float), (self.n_dof,))
        bz = np.broadcast_to(np.asarray(self.beta_z, dtype=float), (self.n_dof,))
        pairs = sorted(set(zip(az.tolist(), bz.tolist())))
        impulses = np.eye(nf)[:, :, None]  # (nf,nf,1): rollout s is a unit impulse at step s
        maps = []
        for a, b in pairs:
            probe = copy.copy(self)  # a 1-DOF system with these coefficients, at rest at 0
            probe.alpha_z, probe.beta_z, probe.y0, probe.goal = a, b, np.zeros(1), np.zeros(1)
            r = DMP.integrate_reference(probe, impulses, n)
            m = np.ascontiguousarray(np.stack([r.y[:, :, 0], r.yd[:, :, 0], r.ydd[:, :, 0]]).transpose(0, 2, 1))
            idx = None if len(pairs) == 1 else np.flatnonzero((az == a) & (bz == b))
            maps.append((idx, m))
        r = DMP.integrate_reference(self, np.zeros((1, nf, self.n_dof)), n)
        free = np.stack([r.y[0], r.yd[0], r.ydd[0]])
        if len(cache) >= 8:  # a few n_steps in use at most; clear() is atomic (no iteration)
            cache.clear()
        cache[key] = (maps, free)
        return maps, free

    def integrate_reference(self, f: np.ndarray, n_steps: int | None = None) -> Trajectory:
        """The semi-implicit Euler loop, step by step.

        Product code, not only the tests' reference of :meth:`integrate`: :meth:`linear_map` builds the
        fast path's map with it, and ``PI2_DMP_REFERENCE=1`` (:attr:`fast_path`) makes :meth:`integrate`
        run it instead of the map, for fleets of mixed CPU families: elementwise IEEE arithmetic gives
        the same bits on every CPU, the map's BLAS product may not.

        With ``n_steps > N`` the system runs on with zero forcing (to check convergence).
        """
        f = np.asarray(f, dtype=float)
        K, N, D = f.shape
        n = N if n_steps is None else int(n_steps)
        y = np.broadcast_to(self.y0, (K, D)).copy()
        z = np.zeros((K, D))
        Y = np.empty((K, n, D))
        YD = np.empty((K, n, D))
        YDD = np.empty((K, n, D))
        az, bz, tau, dt, goal = self.alpha_z, self.beta_z, self.tau, self.dt, self.goal
        zero = np.zeros((K, D))
        for t in range(n):
            ft = f[:, t] if t < N else zero
            zd = (az * (bz * (goal - y) - z) + ft) / tau
            z = z + zd * dt
            yd = z / tau
            y = y + yd * dt
            Y[:, t], YD[:, t], YDD[:, t] = y, yd, zd / tau
        return Trajectory(Y, YD, YDD)

    def run(self, params: np.ndarray) -> Trajectory:
        """Trajectories ``(K,N,D)`` for parameters ``(D,B)``, ``(K,D,B)`` or ``(K,N,D,B)``."""
        return self.integrate(self.forcing(params))
