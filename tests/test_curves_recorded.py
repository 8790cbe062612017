"""The curves of every task × updater recorded before the package layout changed
(``tests/data/curves.json``, written by ``python -m support.curves record``) are reproduced bit for bit,
in one process (``pi2 run``) and through ``pi2 local`` (router + 2 worker processes + learner)."""

from __future__ import annotations

import json
from pathlib import Path

from support import curves

RECORDED = json.loads((Path(__file__).parent / "data" / "curves.json").read_text())


def _cases() -> list[tuple[str, str]]:
    return [tuple(k.split(" ")) for k in sorted(RECORDED["in_process"])]


def test_every_recorded_task_and_updater_is_still_registered():
    tasks, algos = curves.registered()
    assert set(RECORDED["tasks"]) <= set(tasks) and set(RECORDED["algos"]) <= set(algos), (tasks, algos)
    assert len(RECORDED["in_process"]) == len(RECORDED["tasks"]) * len(RECORDED["algos"])


def test_in_process_curves_are_the_recorded_ones_bit_for_bit():
    got = curves.run_child(_cases())
    bad = sorted(k for k in RECORDED["in_process"] if got.get(k) != RECORDED["in_process"][k])
    assert not bad, {k: (got.get(k), RECORDED["in_process"][k]) for k in bad[:3]}


def test_curves_through_pi2_local_are_the_recorded_ones_bit_for_bit(tmp_path):
    cases = [tuple(k.split(" ")) for k in sorted(RECORDED["local"])]
    got = curves.through_local(cases, tmp_path)
    for k in RECORDED["local"]:  # recorded through pi2 local, and equal to the in-process curve then too
        assert RECORDED["local"][k] == RECORDED["in_process"][k]
    bad = sorted(k for k in RECORDED["local"] if got[k] != RECORDED["in_process"][k])
    assert not bad, {k: (got[k], RECORDED["in_process"][k]) for k in bad[:3]}
