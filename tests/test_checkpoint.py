"""The learner's background writer: newest checkpoint wins, writes are spaced, errors are logged and
re-raised only if no later write succeeded. curve.csv and the checkpoint's learner meta: each write
does the work of the new updates only, and gives the bytes of a whole rewrite."""

import threading
import time

import pytest

from pi2_dist.learner.checkpoint import BackgroundWriter


def test_newest_job_wins_and_writes_are_spaced():
    done, starts = [], []
    w = BackgroundWriter(min_interval=0.2)
    for k in range(20):
        w.submit(lambda k=k: (starts.append(time.monotonic()), done.append(k)))
        time.sleep(0.01)
    w.flush()  # flushing runs the pending job at once
    assert done[-1] == 19 and len(done) < 20
    assert all(b - a >= 0.19 for a, b in zip(starts, starts[1:-1]))
    w.close()


def test_a_failed_write_is_logged_and_forgiven_by_a_later_success(caplog):
    w = BackgroundWriter()
    ev = threading.Event()

    def bad():
        ev.set()
        raise OSError("disk full")

    w.submit(bad)
    assert ev.wait(10)
    t0 = time.monotonic()
    while "disk full" not in caplog.text and time.monotonic() - t0 < 10:  # the writer thread logs it
        time.sleep(0.01)
    assert "disk full" in caplog.text
    w.submit(lambda: None)
    w.flush()  # the later write succeeded: nothing to report
    w.submit(bad)
    with pytest.raises(OSError):
        w.close()


def test_rollout_rows_survive_concurrent_appends_and_failed_writes(tmp_path, monkeypatch):
    """The learner thread queues rows while the writer thread appends them; a failed write (disk full)
    leaves no half-written rows and no headerless file, and the next write puts them all down once."""
    import csv

    from pi2_dist.learner.distributed import LearnerConfig, prepare

    lr = prepare(LearnerConfig(task="viapoint-kin-2", updates=2, rollouts=2, seed=1, out=tmp_path / "run",
                               progress=False, reuse=0))
    stop = threading.Event()

    class Row:
        worker, start, end, status = "w0", 1.0, 2.0, "ok"

    def producer():  # bounded: an unbounded tight loop outran the writer and filled 24 GiB once
        for u in range(400):
            if stop.is_set():
                return
            lr._queue_rollouts(u, [(i, Row) for i in range(50)])
            time.sleep(0.0005)

    t = threading.Thread(target=producer)
    t.start()
    try:
        real_open = open
        fail = {"n": 1}

        def flaky_open(path, *a, **kw):
            f = real_open(path, *a, **kw)
            if str(path).endswith("rollouts.csv") and fail["n"]:
                fail["n"] -= 1
                f.write("update,index,worker,start,end,status\r\n0,0,w0,1.0")  # half a write, then the disk is full
                f.close()
                raise OSError("No space left on device")
            return f

        import builtins
        monkeypatch.setattr(builtins, "open", flaky_open)
        with pytest.raises(OSError):
            lr._write_rollouts(lr._rows_queued)
        monkeypatch.setattr(builtins, "open", real_open)
        for _ in range(30):
            lr._write_rollouts(lr._rows_queued)
            time.sleep(0.005)
    finally:
        stop.set()
        t.join()
    lr._write_rollouts(lr._rows_queued)
    with open(tmp_path / "run" / "rollouts.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    keys = [(r["update"], r["index"]) for r in rows]
    assert len(keys) == len(set(keys)) == lr._rows_queued == lr.rollout_rows


# --- curve.csv and the learner meta grow by one update's worth of work per update ------------------

def _row(u, **metrics):
    from pi2_dist.optim.optimizer import CurveRow

    return CurveRow(u, 5 * u, 1.0 / (u + 3), 0.3 - 1e-3 * u, {"via_error": 0.01 * u, **metrics}, 6)


def test_curve_csv_grows_by_the_new_rows_and_reads_as_a_whole_rewrite(tmp_path, monkeypatch):
    """A learner's sequence of write_curve calls (one more row each, its extras with it) formats only
    the new row each time, and the file is after every call byte for byte the whole rewrite; a new
    column, a rollback, a file changed by someone else, a new process or a failed append rewrite it."""
    import builtins

    from pi2_dist.optim import rundir
    from support.references import write_curve_whole

    formatted = []
    cells = rundir._row_cells
    monkeypatch.setattr(rundir, "_row_cells", lambda r, *a: (formatted.append(r.update), cells(r, *a))[1])
    path, want = tmp_path / "curve.csv", tmp_path / "want.csv"
    curve, extra = [], {}

    def write(rows):
        formatted.clear()
        rundir.write_curve(path, list(curve), dict(extra))  # the learner hands copies of its lists
        write_curve_whole(want, curve, extra)
        assert path.read_bytes() == want.read_bytes()
        assert formatted == list(rows)

    write([])  # before the first update: the header
    for u in range(120):
        curve.append(_row(u))
        extra[u] = {"wall": 0.25 * u, "workers": 2}
        write([u])  # the first row brings its metric column: the file is written anew, then appended
    curve.append(_row(120, success=1.0))  # a new metric column
    write(range(121))
    curve.append(_row(121, success=0.0))
    write([121])
    del curve[100:]  # a rollback to update 100: those rows again, new objects
    for u in range(100, 122):
        extra.pop(u, None)
    write(range(100))
    for u in range(100, 110):
        curve.append(_row(u))
        extra[u] = {"wall": 99.0 + u, "workers": 3}
        write([u])
    extra[109] = {"wall": 1.0, "workers": 3}  # the last row's extras replaced
    write(range(110))
    extra[500] = {"note": 1}  # an extra of an update without a row brings a column
    write(range(110))
    with open(path, "a", newline="") as f:  # someone else's row
        f.write("999,0,0.0,0.0,0\r\n")
    write(range(110))
    rundir._WRITTEN.clear()  # a new process (a resumed run)
    write(range(110))
    curve.append(_row(110))
    write([110])

    real_open = builtins.open

    def full_disk(file, mode="r", *a, **kw):
        f = real_open(file, mode, *a, **kw)
        if str(file) == str(path) and "a" in mode:
            f.write("111,555,0.1")  # half a row, then the disk is full
            f.close()
            raise OSError("No space left on device")
        return f

    before = path.read_bytes()
    curve.append(_row(111))
    monkeypatch.setattr(builtins, "open", full_disk)
    with pytest.raises(OSError):
        rundir.write_curve(path, list(curve), dict(extra))
    monkeypatch.setattr(builtins, "open", real_open)
    assert path.read_bytes() == before  # no half-written row
    write(range(112))  # written anew after the failure


def test_read_curve_leaves_out_a_row_being_appended(tmp_path):
    from pi2_dist.optim.rundir import read_curve, write_curve

    path = tmp_path / "curve.csv"
    write_curve(path, [_row(0), _row(1)])
    with open(path, "a", newline="") as f:
        f.write("2,10,0.2")  # a row not yet complete
    assert [r["update"] for r in read_curve(path)] == [0.0, 1.0]


def test_learner_meta_encodes_the_new_extras_only_and_equals_json_dumps(tmp_path, monkeypatch):
    """checkpoint.save with the learner's meta (its per-update extras growing by one entry) encodes one
    entry per save and writes json.dumps's text; a rollback, a replaced newest entry, a non-string key
    or a meta without extras give the same text too."""
    import json

    import numpy as np

    from pi2_dist.learner import checkpoint

    encoded = []
    entry = checkpoint._entry_json
    monkeypatch.setattr(checkpoint, "_entry_json", lambda k, v: (encoded.append(k), entry(k, v))[1])
    state = {"theta": np.zeros((2, 3))}
    extra = {}

    def save(entries, meta=None):
        meta = meta if meta is not None else {"run_id": "r", "rollout_rows": 7 * len(extra), "elapsed": 0.5,
                                              "extra": {str(k): v for k, v in extra.items()}}
        encoded.clear()
        checkpoint.save(tmp_path, state, meta)
        with np.load(tmp_path / checkpoint.CHECKPOINT, allow_pickle=False) as z:
            assert str(z["learner_meta"]) == json.dumps(meta)
        assert encoded == [str(u) for u in entries]

    save([])
    for u in range(60):
        extra[u] = {"wall": round(0.1 * u, 6), "update_s": 0.1, "workers": 2}
        save([u])
    for u in range(40, 60):  # a rollback to update 40
        extra.pop(u, None)
    save(range(40))
    extra[40] = {"wall": 9.0, "update_s": 0.2, "workers": 1}
    save([40])
    extra[40] = {"wall": 9.5, "update_s": 0.2, "workers": 1}  # the newest entry replaced
    save(range(41))
    save([], {"run_id": "r", "extra": {0: {"wall": 1.0}}})  # json.dumps turns the key into "0"
    save([], {"run_id": "r"})
    save([], {"extra": {}, "run_id": "r"})
