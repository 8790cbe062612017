"""The verification bookkeeping: probation, sampling, quarantine, exact comparison, and the chance
that a worker lying on a fraction of its rollouts goes unnoticed (measured against its formula)."""

from __future__ import annotations

import numpy as np
import pytest

from pi2_dist.learner.verify import Verifier, parse_rate, same_rows


def test_a_new_worker_is_checked_in_full_until_its_probation_is_over():
    v = Verifier(rate=0.0, probation=5, seed=1)
    assert v.select("w", "sim", (0, 1, 2)) == (0, 1, 2)
    assert not v.confirm("w", 3) and not v.trusted("w")
    assert v.select("w", "sim", (3, 4)) == (3, 4)
    assert v.confirm("w", 2) and v.trusted("w")
    assert v.select("w", "sim", tuple(range(100))) == ()  # rate 0 once trusted
    assert v.select("robot", "robot", (0, 1)) == ()  # robots are never recomputed


def test_quarantine_is_once_and_survives_a_resume():
    v = Verifier(rate=0.5, probation=0, seed=1)
    assert v.trusted("w")
    assert v.quarantine("w", "lied") and not v.quarantine("w", "again")
    assert v.quarantined("w") and not v.trusted("w") and not v.confirm("w", 100)
    v2 = Verifier(rate=0.5, probation=0, seed=2)
    v2.load_meta(v.meta())
    assert v2.quarantined_workers() == {"w": "lied"}


@pytest.mark.parametrize("text,want", [("all", 1.0), ("off", 0.0), ("0.05", 0.05), (0.2, 0.2)])
def test_verify_rates(text, want):
    assert parse_rate(text) == want


@pytest.mark.parametrize("text", ["-0.1", "1.5", "nan", "sometimes"])
def test_bad_verify_rates_are_refused(text):
    with pytest.raises(ValueError, match="--verify"):
        parse_rate(text)


def test_rows_compare_by_their_bits():
    q = np.array([[1.0, 2.0]])
    args = (q, np.array([0.5]), ["ok"], {"m": np.array([np.nan])})
    assert same_rows(*args, q.copy(), np.array([0.5]), ["ok"], {"m": np.array([np.nan])})  # NaN == NaN
    assert not same_rows(*args, np.nextafter(q, 3), np.array([0.5]), ["ok"], {"m": np.array([np.nan])})
    assert not same_rows(*args, q, np.array([-0.0 + 0.5]), ["diverged"], {"m": np.array([np.nan])})
    assert not same_rows(*args, q, np.array([0.5]), ["ok"], {"m": np.array([1.0])})
    assert not same_rows(*args, q, np.array([0.5]), ["ok"], {})
    z = (np.zeros((1, 2)), np.array([0.0]), ["ok"], {})
    assert not same_rows(*z, np.array([[0.0, -0.0]]), np.array([0.0]), ["ok"], {})  # -0.0 is another bit pattern


@pytest.mark.parametrize("rate,fraction,n", [(0.05, 1.0, 20), (0.05, 0.1, 300), (0.2, 0.25, 40)])
def test_the_chance_a_lie_goes_unnoticed_is_one_minus_rate_times_fraction_to_the_n(rate, fraction, n):
    """A trusted worker delivers n rollouts in tickets of 3 and lies on a random ``fraction`` of them;
    it goes unnoticed when no lie is among the sampled rollouts: (1 − rate·fraction)^n."""
    runs, unnoticed = 4000, 0
    rng = np.random.default_rng(7)
    for k in range(runs):
        v = Verifier(rate=rate, probation=0, seed=1000 + k)
        caught = False
        for start in range(0, n, 3):
            idx = tuple(range(start, min(start + 3, n)))
            lies = {i for i in idx if rng.random() < fraction}
            if lies & set(v.select("w", "sim", idx)):
                caught = True
                break
        unnoticed += not caught
    want = (1 - rate * fraction) ** n
    sd = (want * (1 - want) / runs) ** 0.5
    assert abs(unnoticed / runs - want) < 4 * sd + 1e-3, (unnoticed / runs, want)
