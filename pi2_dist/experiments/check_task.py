"""``pi2 check-task NAME``: what a worker and the learner need of a task, checked before a long run.

Each check is one :class:`Check` (``PASS``, ``FAIL`` or ``SKIP`` and a one-line detail), in this
order; a check that needs an earlier one to hold is skipped when that one failed:

``build``        the task's entry point loads and ``registry.make(name)`` builds it
``layout``       the DMP matches ``layout``; θ₀ ``(D,B)``, σ₀ ``(D,)`` finite; R ``(B,B)`` symmetric positive definite
``shapes``       ``execute`` gives ``ok (K,)``; ``cost`` gives float ``q (K,N)``, ``φ (K,)``; each metric ``(K,)``
``statuses``     ``rollout`` gives one status of ``core.task.STATUSES`` and one reason per rollout
``theta0``       the noiseless rollout of θ₀ is ``ok`` with finite costs within the wire's bound
``noisy``        every rollout of θ₀ + ε at σ₀ is ``ok`` with finite costs (none diverges)
``determinism``  the same job twice, and on a freshly built task object, gives the same bits
``batch``        each rollout gives the same bits alone, in the whole batch and in a split batch
``threads``      the same bits with ``--threads`` 1 and more (``mujoco.rollout``'s thread pool)
``time``         wall time per rollout in a batch of K (informative)
``estimate``     a run's duration, from a few real updates (informative)

Rollouts run through :func:`pi2_dist.sim.execute.report_rollouts`, the function a worker and the
learner's verification call, so "same bits" here is what the learner's checks of a worker need:
results are pure functions of ``(seed, update, index, θ, σ)``, whichever batch or thread ran them.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from pi2_dist.core import registry
from pi2_dist.core.noise import EVAL_INDEX, NOISE_MODES
from pi2_dist.core.task import STATUSES, Task
from pi2_dist.protocol import codec
from pi2_dist.sim.execute import report_rollouts, rollout_params

PASS, FAIL, SKIP = "PASS", "FAIL", "SKIP"
ORDER = ("build", "layout", "shapes", "statuses", "theta0", "noisy", "determinism", "batch", "threads", "time",
         "estimate")
#: what each check needs to have passed before it can say anything
NEEDS = {"layout": ("build",), "shapes": ("layout",), "statuses": ("shapes",), "theta0": ("shapes",),
         "noisy": ("shapes",), "determinism": ("shapes",), "batch": ("determinism",), "threads": ("determinism",),
         "time": ("shapes",), "estimate": ("shapes",)}
#: seconds of messaging per update that ``pi2 local`` adds (docs/performance.md: ≈ 2.5–3.7 ms)
MESSAGING_S = 0.003


@dataclass
class Check:
    name: str
    status: str  # PASS, FAIL or SKIP
    detail: str

    def line(self) -> str:
        return f"{self.status} {self.name:<11} {self.detail}"


@dataclass(frozen=True)
class Settings:
    rollouts: int = 6  # K of the checked batches
    seed: int = 0
    noise: str = "rollout"
    threads: int = 2  # compared with 1
    run_updates: int = 100  # the estimated run
    run_rollouts: int = 10
    run_reuse: int = 5
    workers: int = 2

    def validate(self) -> None:
        if self.rollouts < 2:
            raise ValueError(f"--rollouts must be >= 2 (a batch to split), got {self.rollouts}")
        if self.threads < 2:
            raise ValueError(f"--threads must be >= 2 (compared with 1 thread), got {self.threads}")
        if self.noise not in NOISE_MODES:
            raise ValueError(f"unknown noise mode {self.noise!r}; known: {', '.join(NOISE_MODES)}")
        if self.seed < 0 or self.run_updates < 1 or self.workers < 1:
            raise ValueError("need --seed >= 0, --updates >= 1 and --workers >= 1")
        if not 0 <= self.run_reuse < self.run_rollouts:
            raise ValueError(f"need 0 <= reuse < rollouts for the estimate, got {self.run_reuse}, {self.run_rollouts}")


class _Failed(Exception):
    """A check's failure, its message the detail."""


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if not isinstance(e, _Failed) else text


def _fmt(x: float) -> str:
    return f"{x:.4g}"


def _bits(r) -> tuple:
    """A report's values as bytes (NaN-safe, -0.0 told from 0.0), for comparisons bit for bit."""
    q, phi, status, reason, metrics = r
    return (np.ascontiguousarray(q, "<f8").tobytes(), np.ascontiguousarray(phi, "<f8").tobytes(), tuple(status),
            tuple(sorted((k, np.ascontiguousarray(v, "<f8").tobytes()) for k, v in metrics.items())))


def _rows(r, k: int):
    """Rollout ``k`` of a report, as a one-rollout report."""
    q, phi, status, reason, metrics = r
    return (q[k:k + 1], phi[k:k + 1], status[k:k + 1], reason[k:k + 1], {n: v[k:k + 1] for n, v in metrics.items()})


def _first_difference(a, b, indices) -> str:
    """Which rollout and signal of two reports of the same indices differ first, and by how much."""
    qa, pa, sa, _, ma = a
    qb, pb, sb, _, mb = b
    for k, i in enumerate(indices):
        if sa[k] != sb[k]:
            return f"rollout {i}: status {sa[k]} vs {sb[k]}"
        for label, x, y in [("q", qa[k], qb[k]), ("phi", pa[k], pb[k])] + \
                [(n, ma[n][k], mb.get(n, np.full_like(ma[n], np.nan))[k]) for n in ma]:
            if np.asarray(x, "<f8").tobytes() != np.asarray(y, "<f8").tobytes():
                with np.errstate(invalid="ignore"):
                    d = np.nanmax(np.abs(np.asarray(x, float) - np.asarray(y, float))) if np.size(x) else np.nan
                return f"rollout {i}: {label} differs (max |diff| {d:.3g})"
    if set(ma) != set(mb):
        return f"metrics {sorted(ma)} vs {sorted(mb)}"
    return "the reports differ"


class Checker:
    """The checks of one task, run in :data:`ORDER` by :meth:`run`."""

    def __init__(self, name: str, settings: Settings = Settings()) -> None:
        settings.validate()
        self.name = name
        self.s = settings
        self.task: Task | None = None
        self.results: dict[str, Check] = {}

    # --- helpers ------------------------------------------------------------------------------
    def job(self, indices, *, task: Task | None = None, threads: int = 1, update: int = 0):
        t = task or self.task
        return report_rollouts(t, run_seed=self.s.seed, update=update, theta=t.initial_theta(), sigma=t.sigma0(),
                               noise_mode=self.s.noise, indices=list(indices), threads=threads)

    @property
    def indices(self) -> list[int]:
        """The checked batch: the noiseless rollout and K−1 noisy ones, as a worker's first wave."""
        return [EVAL_INDEX, *range(self.s.rollouts - 1)]

    def run(self) -> list[Check]:
        for name in ORDER:
            failed = [n for n in NEEDS.get(name, ()) if self.results[n].status != PASS]
            if failed:
                self.results[name] = Check(name, SKIP, f"needs {', '.join(failed)}")
                continue
            try:
                detail = getattr(self, f"check_{name}")()
                self.results[name] = Check(name, PASS, detail)
            except Exception as e:  # noqa: BLE001 - a task's failure of any kind is the check's result
                self.results[name] = Check(name, FAIL, _one_line(e))
        return [self.results[n] for n in ORDER]

    # --- the checks -----------------------------------------------------------------------------
    def check_build(self) -> str:
        t0 = time.perf_counter()
        self.task = registry.make(self.name)
        if not isinstance(self.task, Task):
            raise _Failed(f"the factory gave a {type(self.task).__name__}, not a Task")
        return f"{type(self.task).__module__}.{type(self.task).__name__} in {1e3 * (time.perf_counter() - t0):.0f} ms"

    def check_layout(self) -> str:
        t = self.task
        lay = t.layout
        dmp = t.dmp()
        D, B, N = lay.n_dof, lay.n_basis, lay.n_steps
        if (dmp.n_dof, dmp.n_basis, dmp.n_steps) != (D, B, N):
            raise _Failed(f"dmp() is {dmp.n_dof} DOF x {dmp.n_basis} kernels x {dmp.n_steps} steps, layout says "
                          f"{D} x {B} x {N}")
        th, sig, R = (np.asarray(x) for x in (t.initial_theta(), t.sigma0(), t.control_cost_matrix()))
        if th.shape != (D, B) or not np.all(np.isfinite(th)):
            raise _Failed(f"initial_theta() has shape {th.shape} (or non-finite values); expected ({D}, {B})")
        if sig.shape != (D,) or not np.all(np.isfinite(sig)) or np.any(sig < 0) or not np.any(sig > 0):
            raise _Failed(f"sigma0() must be ({D},) finite, >= 0 and not all 0; got shape {sig.shape}: {sig}")
        if R.shape != (B, B) or not np.all(np.isfinite(R)) or not np.allclose(R, R.T):
            raise _Failed(f"control_cost_matrix() must be a finite symmetric ({B}, {B}); got shape {R.shape}")
        if np.min(np.linalg.eigvalsh(R)) <= 0:
            raise _Failed("control_cost_matrix() is not positive definite (PI²'s projection M needs R⁻¹)")
        return f"{D} DOF x {B} kernels, N = {N} steps of {lay.dt:g} s; σ₀ {_fmt(float(np.max(sig)))}"

    def check_shapes(self) -> str:
        t = self.task
        K, N = self.s.rollouts, t.layout.n_steps
        params = rollout_params(t, run_seed=self.s.seed, update=0, theta=t.initial_theta(), sigma=t.sigma0(),
                                noise_mode=self.s.noise, indices=self.indices)
        signals, ok = t.execute(t.dmp().run(params), threads=1)
        ok = np.asarray(ok)
        if ok.shape != (K,) or ok.dtype != bool:
            raise _Failed(f"execute() gave ok of shape {ok.shape} and dtype {ok.dtype}; expected ({K},) bool")
        q, phi = t.cost(signals)
        q, phi = np.asarray(q), np.asarray(phi)
        for label, a, shape in (("q", q, (K, N)), ("phi", phi, (K,))):
            if a.shape != shape or a.dtype.kind != "f":
                raise _Failed(f"cost() gave {label} of shape {a.shape} and dtype {a.dtype}; expected {shape} float")
        mets = t.metrics(signals)
        for k, v in mets.items():
            v = np.asarray(v)
            if not isinstance(k, str) or v.shape != (K,) or v.dtype.kind not in "fiub":
                raise _Failed(f"metrics() gave {k!r} of shape {v.shape} and dtype {v.dtype}; expected ({K},) numbers")
        names = ", ".join(mets) if mets else "none"
        return f"q ({K}, {N}), phi ({K},) {q.dtype}; metrics ({K},): {names}"

    def check_statuses(self) -> str:
        t = self.task
        K = self.s.rollouts
        params = rollout_params(t, run_seed=self.s.seed, update=0, theta=t.initial_theta(), sigma=t.sigma0(),
                                noise_mode=self.s.noise, indices=self.indices)
        res = t.rollout(params, threads=1)
        status = list(res.status)
        reason = list(res.reason) if res.reason else [""] * K
        if len(status) != K or len(reason) != K:
            raise _Failed(f"rollout() gave {len(status)} statuses and {len(reason)} reasons for {K} rollouts")
        bad = sorted({s for s in status if s not in STATUSES})
        if bad:
            raise _Failed(f"rollout() gave status {bad[0]!r}; valid: {', '.join(STATUSES)}")
        if not all(isinstance(r, str) for r in reason):
            raise _Failed("rollout() gave a reason that is not a string")
        if any(s == "ok" and r for s, r in zip(status, reason)):
            raise _Failed("rollout() gave a reason for an ok rollout")
        counts = {s: status.count(s) for s in STATUSES if status.count(s)}
        return ", ".join(f"{n} {s}" for s, n in counts.items())

    def check_theta0(self) -> str:
        q, phi, status, reason, metrics = self.job([EVAL_INDEX])
        if status[0] != "ok":
            raise _Failed(f"the noiseless rollout of θ₀ is {status[0]}: {reason[0]}")
        total = float(np.sum(q[0]) + phi[0])
        if not np.isfinite(total) or abs(total) > codec.MAX_COST:
            raise _Failed(f"θ₀ costs {total} (beyond the wire's bound of {codec.MAX_COST:g})")
        mets = "".join(f", {k} {_fmt(float(v[0]))}" for k, v in metrics.items())
        return f"cost Σq + φ = {_fmt(total)}{mets}"

    def check_noisy(self) -> str:
        K = self.s.rollouts
        q, phi, status, reason, metrics = self.job(range(K))
        bad = [k for k in range(K) if status[k] != "ok"]
        if bad:
            return_reason = reason[bad[0]] or "no reason given"
            raise _Failed(f"{len(bad)}/{K} rollouts at σ₀ are not ok (rollout {bad[0]}: {status[bad[0]]}: "
                          f"{return_reason})")
        total = q.sum(axis=1) + phi
        if not np.all(np.isfinite(total)):
            raise _Failed("a noisy rollout has a non-finite total cost")
        spread = "" if np.ptp(total) > 0 else "; all equal: the cost does not depend on θ?"
        return f"{K} rollouts ok, cost {_fmt(float(total.min()))} … {_fmt(float(total.max()))}{spread}"

    def check_determinism(self) -> str:
        idx = self.indices
        a = self.job(idx)
        b = self.job(idx)
        if _bits(a) != _bits(b):
            raise _Failed(f"the same job twice gives other bits: {_first_difference(a, b, idx)}")
        fresh = registry.make(self.name)
        c = self.job(idx, task=fresh)
        if _bits(a) != _bits(c):
            raise _Failed(f"a freshly built task gives other bits: {_first_difference(a, c, idx)}")
        return f"{len(idx)} rollouts twice and on a fresh task object: the same bits"

    def check_batch(self) -> str:
        idx = self.indices
        whole = self.job(idx)
        for k, i in enumerate(idx):  # alone
            alone = self.job([i])
            if _bits(alone) != _bits(_rows(whole, k)):
                raise _Failed(f"rollout {i} alone differs from rollout {i} in a batch of {len(idx)}: "
                              f"{_first_difference(_rows(whole, k), alone, [i])}")
        cut = max(1, len(idx) // 3)  # a split a worker may get: first wave, then the rest
        for part in (idx[:cut], idx[cut:]):
            got = self.job(part)
            pos = [idx.index(i) for i in part]
            want = tuple(_bits(_rows(whole, p)) for p in pos)
            have = tuple(_bits(_rows(got, k)) for k in range(len(part)))
            if want != have:
                k = next(k for k in range(len(part)) if want[k] != have[k])
                raise _Failed(f"rollout {part[k]} in a batch of {len(part)} differs from a batch of {len(idx)}")
        return f"batches of 1, {cut}, {len(idx) - cut} and {len(idx)}: the same bits"

    def check_threads(self) -> str:
        idx = self.indices
        one = self.job(idx, threads=1)
        for n in (self.s.threads, 1):  # then 1 again: a pool left behind must not change the bits
            got = self.job(idx, threads=n)
            if _bits(got) != _bits(one):
                raise _Failed(f"--threads {n} gives other bits than --threads 1: {_first_difference(one, got, idx)}")
        return f"threads 1 and {self.s.threads}: the same bits"

    def check_time(self) -> str:
        idx = list(range(self.s.rollouts))
        best = np.inf
        for rep in range(2):
            t0 = time.perf_counter()
            self.job(idx, update=1 + rep)
            best = min(best, time.perf_counter() - t0)
        self.per_rollout = best / len(idx)
        return f"{1e3 * self.per_rollout:.3g} ms per rollout (batch of {len(idx)}, 1 thread)"

    def check_estimate(self) -> str:
        """Three real updates in this process (simulation + the PI² update), extrapolated."""
        from pi2_dist.learner.inprocess import step
        from pi2_dist.optim.factory import make_optimizer

        s = self.s
        opt = make_optimizer("pi2", self.task, n_updates=s.run_updates, n_rollouts=s.run_rollouts,
                             n_reuse=s.run_reuse, seed=s.seed, noise_mode=s.noise, annealing="linear")
        times = []
        for _ in range(min(3, s.run_updates)):
            t0 = time.perf_counter()
            step(self.task, opt)
            times.append(time.perf_counter() - t0)
        later = times[1:] or times
        per_update = float(np.median(later))
        inprocess = times[0] + per_update * (s.run_updates - 1)
        per_rollout = getattr(self, "per_rollout", None)  # set by the time check
        sim = per_update if per_rollout is None else per_rollout * (s.run_rollouts - s.run_reuse + 1)
        learner = max(0.0, per_update - sim)
        local = times[0] + (s.run_updates - 1) * (sim / s.workers + learner + MESSAGING_S)
        return (f"{s.run_updates} updates of K={s.run_rollouts}: ~{_duration(inprocess)} with pi2 run, "
                f"~{_duration(local)} with pi2 local --workers {s.workers} after its few seconds of start-up "
                f"({1e3 * per_update:.3g} ms per update here)")


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.2g} s" if seconds < 10 else f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def check(name: str, settings: Settings = Settings()) -> list[Check]:
    """All checks of task ``name``, in :data:`ORDER`."""
    return Checker(name, settings).run()


def as_json(name: str, checks: list[Check]) -> dict:
    return {"task": name, "ok": all(c.status == PASS for c in checks), "checks": [asdict(c) for c in checks]}

