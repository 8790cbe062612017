"""The task card: what a worker written without pi2_dist needs to run a task and compute its costs.

A learner serves one card per run (a queryable on ``pi2/v1/run/<run>/card``, :func:`keys.card`). The
card is a msgpack map ``{"v": 1, "type": "card", "card_version": 1, ...}`` (``docs/protocol.md``,
"The task card"): the policy layout, the DMP's coefficients *and its precomputed basis* (so a worker
needs no ``exp`` of its own), the control-cost matrix, how the DMP output is executed (a kinematic
model, or MuJoCo with the MJCF text in the card), the cost terms and their weights, and which metrics
feed which ``curve.csv`` columns. ``card_version`` changes when the meaning of a field changes; a
worker refuses a card whose version it does not know (and declines the run's tickets).

The task-specific parts come from :meth:`pi2_dist.core.task.Task.card`; :func:`build` adds the parts
every task shares (layout, DMP, ``R``). Floats travel as msgpack float64, so every value is exact.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import msgspec
import numpy as np
from msgspec import Meta, Struct

from pi2_dist.core.dmp import DMP
from pi2_dist.core.task import Task

from .codec import MAX_DIM, MAX_MESSAGE_BYTES, MAX_STEPS, CodecError
from .keys import NAME_RE

CARD_VERSION = 1
#: how the learner integrates the DMP (and so what its own recomputations give, bit for bit):
#: ``reference`` the step-by-step loop (``PI2_DMP_REFERENCE=1``), ``linear-map`` the BLAS fast path
INTEGRATIONS = ("reference", "linear-map")

Name = Annotated[str, Meta(pattern=NAME_RE.pattern)]
Floats = list[float]


class DmpSpec(Struct, frozen=True, kw_only=True):
    """The DMP of the task (``docs/protocol.md``, "DMP integration")."""

    y0: Floats  # (D,)
    goal: Floats  # (D,)
    alpha_z: Floats  # (D,) per DOF
    beta_z: Floats  # (D,)
    alpha_x: float
    tau: float
    centers: Floats  # (B,) c_m
    widths: Floats  # (B,) D_m
    phase: Floats  # (N,) x_t at the start of step t
    basis: list[Floats]  # g (N,B): ψ(x_t) x_t / Σ_m ψ_m(x_t)
    most_active: list[int]  # (N,) argmax_m ψ_m(x_t) (basis noise)
    forcing_scale: Floats  # (D,) f_{t,d} = forcing_scale_d · Σ_b p_{t,d,b} g_{t,b}
    integration: Literal[INTEGRATIONS]


class Execution(Struct, frozen=True, kw_only=True):
    """How the DMP output becomes the recorded signals; ``kind`` names a model of the docs."""

    kind: str
    mjcf: list[str] = []  # MuJoCo models (one per condition), the exact text to load
    substeps: int = 1  # simulation steps per policy step
    initial_qpos: Floats = []
    params: dict[str, Any] = {}


class CostSpec(Struct, frozen=True, kw_only=True):
    """The cost terms: ``kind`` names a formula of the docs, ``params`` its weights and constants."""

    kind: str
    params: dict[str, Any] = {}


class Card(Struct, frozen=True, kw_only=True, tag="card", tag_field="type"):
    v: Literal[1] = 1
    card_version: int = CARD_VERSION
    run: Name
    task: Name
    n_dof: Annotated[int, Meta(ge=1, le=MAX_DIM)]
    n_basis: Annotated[int, Meta(ge=2, le=MAX_DIM)]
    n_steps: Annotated[int, Meta(ge=1, le=MAX_STEPS)]
    duration: float
    dt: float
    dmp: DmpSpec
    control_cost: list[Floats]  # R (B,B): the learner adds ½ Σ_d θ_dᵀ R θ_d per step
    execution: Execution
    cost: CostSpec
    metrics: list[Name]  # what a result's ``metrics`` carries
    curve: dict[Name, Name]  # curve.csv column -> the metric of the noiseless rollout it shows

    def __post_init__(self) -> None:
        D, B, N, d = self.n_dof, self.n_basis, self.n_steps, self.dmp
        lengths = {"dmp.y0": (d.y0, D), "dmp.goal": (d.goal, D), "dmp.alpha_z": (d.alpha_z, D),
                   "dmp.beta_z": (d.beta_z, D), "dmp.centers": (d.centers, B), "dmp.widths": (d.widths, B),
                   "dmp.phase": (d.phase, N), "dmp.basis": (d.basis, N), "dmp.most_active": (d.most_active, N),
                   "dmp.forcing_scale": (d.forcing_scale, D), "control_cost": (self.control_cost, B)}
        for where, (v, n) in lengths.items():
            if len(v) != n:
                raise ValueError(f"{where} has {len(v)} entries, expected {n}")
        if any(len(row) != B for row in d.basis) or any(len(row) != B for row in self.control_cost):
            raise ValueError(f"dmp.basis and control_cost rows must have {B} entries")
        if any(not 0 <= a < B for a in d.most_active):
            raise ValueError("dmp.most_active must index a kernel")


def _floats(a) -> list:
    return np.asarray(a, dtype=float).tolist()


def build(task: Task, run: str) -> Card:
    """The card of ``task`` for run ``run``: the shared parts from the task's layout and DMP, the rest
    from :meth:`Task.card`."""
    lay, dmp = task.layout, task.dmp()
    spec = task.card()
    D = lay.n_dof
    extra = dict(spec.get("dmp", {}))
    dmp_spec = DmpSpec(
        y0=_floats(dmp.y0), goal=_floats(dmp.goal),
        alpha_z=_floats(np.broadcast_to(dmp.alpha_z, (D,))), beta_z=_floats(np.broadcast_to(dmp.beta_z, (D,))),
        alpha_x=float(dmp.alpha_x), tau=float(dmp.tau), centers=_floats(dmp.centers), widths=_floats(dmp.widths),
        phase=_floats(dmp.phase(dmp.n_steps)), basis=_floats(dmp.g), most_active=[int(i) for i in dmp.most_active],
        forcing_scale=_floats(extra.get("forcing_scale", np.ones(D))),
        integration="linear-map" if DMP.fast_path else "reference")
    ex, co = spec.get("execution", {"kind": "unspecified"}), spec.get("cost", {"kind": "unspecified"})
    return Card(run=run, task=task.name, n_dof=D, n_basis=lay.n_basis, n_steps=lay.n_steps,
                duration=float(lay.duration), dt=float(lay.dt), dmp=dmp_spec,
                control_cost=_floats(task.control_cost_matrix()),
                execution=Execution(**_plain(ex)),
                cost=CostSpec(kind=co["kind"], params=_plain(co.get("params", {}))),
                metrics=list(spec.get("metrics", [])), curve=dict(spec.get("curve", {})))


def _plain(v):
    """numpy values as msgpack-native ones (arrays as nested lists of floats)."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.bool_, bool)):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    return v


_ENCODER = msgspec.msgpack.Encoder()
_DECODER = msgspec.msgpack.Decoder(Card)


def encode(card: Card) -> bytes:
    return _ENCODER.encode(card)


def decode(data: bytes) -> Card:
    """A card from the wire, validated; anything else raises :class:`CodecError` (reason ``size``,
    ``version`` for another ``card_version``, or ``field``)."""
    if len(data) > MAX_MESSAGE_BYTES:
        raise CodecError("size", f"card of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        card = _DECODER.decode(data)
    except (msgspec.ValidationError, msgspec.DecodeError, ValueError) as e:
        raise CodecError("field", f"card: {e}") from None
    if card.card_version != CARD_VERSION:
        raise CodecError("version", f"card_version {card.card_version} (this side reads {CARD_VERSION})")
    return card
