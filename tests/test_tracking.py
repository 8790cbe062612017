"""``--track mlflow`` / ``--track tensorboard``: what the real MLflow and TensorBoard stored, read back
with their own readers (MlflowClient, EventAccumulator), equals the run directory's curve.csv."""

import csv
import json
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

PI2 = str(Path(sys.executable).with_name("pi2"))
TASK = "viapoint-kin-2"


def pi2(*args, env=None, timeout=180, cwd=None):
    return subprocess.run([PI2, *args], capture_output=True, text=True, timeout=timeout, env=env, cwd=cwd)


def curve_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="session")
def migrated_db(tmp_path_factory):
    """An empty MLflow SQLite store with its tables made (copied per test: creating them takes seconds)."""
    from mlflow import MlflowClient

    db = tmp_path_factory.mktemp("mlflow") / "base.db"
    MlflowClient(tracking_uri=f"sqlite:///{db}").search_experiments()
    return db


def mlflow_runs(uri, experiment):
    from mlflow import MlflowClient

    c = MlflowClient(tracking_uri=uri)
    exp = c.get_experiment_by_name(experiment)
    assert exp is not None, f"no experiment {experiment!r} in {uri}"
    return c, c.search_runs([exp.experiment_id])


def assert_mlflow_curve(client, run_id, rows, *, skip=()):
    """Every column of curve.csv is a metric whose history is the column, step = update, exactly."""
    for col in rows[0]:
        if col == "update" or col in skip:
            continue
        want = [(int(r["update"]), float(r[col])) for r in rows if r[col] != ""]
        got = sorted((m.step, m.value) for m in client.get_metric_history(run_id, col))
        assert got == want, col


def tb_scalars(logdir):
    """Scalars, the config text and images of a log directory, as TensorBoard's server reads them
    (the plugin event accumulator: every summary a tensor, runs restarted at a step purged)."""
    from tensorboard.backend.event_processing.plugin_event_accumulator import EventAccumulator
    from tensorboard.util import tensor_util

    ea = EventAccumulator(str(logdir), size_guidance={"tensors": 0})
    ea.Reload()

    def values(tag):
        return [(e.step, tensor_util.make_ndarray(e.tensor_proto)) for e in ea.Tensors(tag)]

    def tags(plugin):
        try:
            return ea.PluginTagToContent(plugin)
        except KeyError:  # nothing of that plugin (yet)
            return {}

    scalars = {t: [(s, v.item()) for s, v in values(t)] for t in tags("scalars")}
    text = values("config")[0][1].item().decode() if "config" in tags("text") else ""
    images = {t: [v[2] for _, v in values(t)] for t in tags("images")}
    return scalars, text, images


def assert_tb_curve(scalars, rows, *, skip=()):
    for col in rows[0]:
        if col == "update" or col in skip:
            continue
        want = [(int(r["update"]), float(r[col])) for r in rows if r[col] != ""]
        assert sorted(scalars[col]) == want, col


def test_run_tracked_in_both_equals_curve_csv_and_changes_nothing(tmp_path):
    out, plain = tmp_path / "run", tmp_path / "plain"
    args = ["run", "--task", TASK, "-U", "4", "-K", "4", "--reuse", "2", "--seed", "3"]
    p = pi2(*args, "--out", str(out), "--track", "mlflow", "--track", "tensorboard")
    assert p.returncode == 0, p.stderr
    assert pi2(*args, "--out", str(plain)).returncode == 0
    # tracking does not change the run: the curve is the untracked run's, byte for byte
    assert (out / "curve.csv").read_bytes() == (plain / "curve.csv").read_bytes()
    rows = curve_rows(out / "curve.csv")
    assert len(rows) == 5 and "via_error" in rows[0]

    client, runs = mlflow_runs(f"sqlite:///{out / 'mlflow.db'}", TASK)  # the default store
    assert [r.info.status for r in runs] == ["FINISHED"]
    run = runs[0]
    assert_mlflow_curve(client, run.info.run_id, rows)
    run_table = tomllib.loads((out / "config.toml").read_text())["run"]
    for k in ("task", "algo", "rollouts", "seed", "updates", "noise", "annealing", "reuse"):
        assert run.data.params[k] == str(run_table[k]), k
    assert run.data.params["opt.n_reuse"] == "2" and run.data.params["opt.n_rollouts"] == "4"
    arts = {a.path for a in client.list_artifacts(run.info.run_id, "figures")}
    assert {"figures/curve.png", "figures/path.png"} <= arts
    png = Path(client.download_artifacts(run.info.run_id, "figures/curve.png", str(tmp_path)))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    scalars, text, images = tb_scalars(out / "tb")  # the default log directory
    assert_tb_curve(scalars, rows)
    assert "| seed | 3 |" in text and f"| task | {TASK} |" in text
    assert {"figures/curve", "figures/path"} <= set(images)
    assert all(im[0][:8] == b"\x89PNG\r\n\x1a\n" for im in images.values())


def test_local_tracked_equals_curve_csv_with_wall_clock_columns(tmp_path, migrated_db):
    out, store, logdir = tmp_path / "run", tmp_path / "store.db", tmp_path / "tblogs"
    shutil.copy(migrated_db, store)
    p = pi2("local", "--task", TASK, "--workers", "1", "-U", "3", "-K", "4", "--seed", "1", "--out", str(out),
            "--no-progress", "--track", f"mlflow:sqlite:///{store}", "--track", f"tensorboard:{logdir}")
    assert p.returncode == 0, p.stderr
    rows = curve_rows(out / "curve.csv")
    assert {"update_s", "wall", "workers"} <= set(rows[0])
    assert not (out / "mlflow.db").exists() and not (out / "tb").exists()  # the targets given were used

    client, runs = mlflow_runs(f"sqlite:///{store}", TASK)
    assert [r.info.status for r in runs] == ["FINISHED"]
    rid = runs[0].info.run_id
    assert_mlflow_curve(client, rid, rows)
    # rollouts/s of an update: the rollouts it adds over its wall time
    want = [(int(b["update"]), (float(b["rollouts"]) - float(a["rollouts"])) / float(b["update_s"]))
            for a, b in zip(rows, rows[1:])]
    assert sorted((m.step, m.value) for m in client.get_metric_history(rid, "rollouts_per_s")) == want
    from pi2_dist.learner import checkpoint

    _, meta = checkpoint.load(out)
    assert runs[0].data.metrics["run/reassigned"] == meta["reassigned"]
    assert runs[0].data.metrics["run/rollouts_run"] == meta["rollouts_run"]
    assert runs[0].data.params["run_id"] == meta["run_id"]
    assert {a.path for a in client.list_artifacts(rid, "run")} >= {"run/curve.csv", "run/rollouts.csv"}

    scalars, _, images = tb_scalars(logdir)
    assert_tb_curve(scalars, rows)
    assert sorted(scalars["rollouts_per_s"]) == want
    assert "figures/curve" in images


def test_compare_groups_its_runs_under_one_parent(tmp_path, migrated_db):
    out = tmp_path / "cmp"
    out.mkdir()
    shutil.copy(migrated_db, out / "mlflow.db")  # the default store, its tables already made
    p = pi2("compare", "--task", TASK, "--algos", "pi2,pibb", "--seeds", "2", "-U", "2", "-K", "4", "--reuse", "2",
            "--out", str(out), "--no-plots", "--track", "mlflow", "--track", "tensorboard")
    assert p.returncode == 0, p.stderr
    client, runs = mlflow_runs(f"sqlite:///{out / 'mlflow.db'}", TASK)
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    assert len(parents) == 1 and len(runs) == 5
    parent = parents[0]
    assert parent.data.tags["pi2.kind"] == "compare" and parent.data.params["algos"] == "pi2,pibb"
    children = client.search_runs([parent.info.experiment_id],
                                  filter_string=f"tags.mlflow.parentRunId = '{parent.info.run_id}'")
    assert sorted(c.info.run_name for c in children) == ["pi2/seed0", "pi2/seed1", "pibb/seed0", "pibb/seed1"]
    for c in children:
        algo, seed = c.info.run_name.split("/")
        d = out / algo / seed
        assert c.info.status == "FINISHED"
        assert_mlflow_curve(client, c.info.run_id, curve_rows(d / "curve.csv"))
        meta = json.loads((d / "run.json").read_text())
        assert c.data.params["algo"] == algo and c.data.params["seed"] == str(meta["seed"])
        assert c.data.params["opt.n_rollouts"] == str(meta["settings"]["n_rollouts"])
        assert "figures/curve.png" in {a.path for a in client.list_artifacts(c.info.run_id, "figures")}
    assert {a.path for a in client.list_artifacts(parent.info.run_id, "run")} == {"run/compare.json"}
    # TensorBoard: one subdirectory per child, each with the child's curve
    subdirs = sorted(str(p.parent.relative_to(out / "tb")) for p in (out / "tb").rglob("events.out.tfevents.*"))
    assert subdirs == [".", "pi2/seed0", "pi2/seed1", "pibb/seed0", "pibb/seed1"]
    for algo in ("pi2", "pibb"):
        for seed in ("seed0", "seed1"):
            scalars, _, _ = tb_scalars(out / "tb" / algo / seed)
            assert_tb_curve(scalars, curve_rows(out / algo / seed / "curve.csv"))


def test_tracker_logs_rows_as_they_appear_and_again_after_a_rewrite(tmp_path):
    """Live: rows reach TensorBoard while the run goes on; a rewritten curve (a rollback replayed) is
    logged again from its first changed row, and TensorBoard's reader keeps the rewritten values."""
    import time

    from pi2_dist.experiments.tracking import Target, Tracker
    from pi2_dist.optim.base import CurveRow
    from pi2_dist.optim.rundir import write_curve

    d = tmp_path / "run"
    d.mkdir()
    curve = [CurveRow(u, 4 * u, 100.0 / (u + 1), 1.0, {"via_error": 0.1 / (u + 1)}, 4) for u in range(3)]
    tr = Tracker(d, [Target("tensorboard")], plots=False, interval=0.05).start()
    try:
        write_curve(d / "curve.csv", curve)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and len(tb_scalars(d / "tb")[0].get("cost", [])) < 3:
            time.sleep(0.05)
        assert sorted(tb_scalars(d / "tb")[0]["cost"]) == [(u, 100.0 / (u + 1)) for u in range(3)]
        replay = curve[:1] + [CurveRow(u, 4 * u, 7.0 + u, 1.0, {"via_error": 0.5}, 4) for u in (1, 2, 3)]
        write_curve(d / "curve.csv", replay)
    finally:
        tr.finish()
    scalars, _, _ = tb_scalars(d / "tb")
    assert sorted(scalars["cost"]) == [(0, 100.0), (1, 8.0), (2, 9.0), (3, 10.0)]


def test_bad_track_values_are_one_line_and_write_nothing(tmp_path):
    out = tmp_path / "run"
    for spec in ("wandb", "mlflow:", "tensorboard:"):
        p = pi2("run", "--task", TASK, "-U", "1", "-K", "4", "--reuse", "2", "--out", str(out), "--track", spec)
        assert p.returncode == 2 and p.stderr.startswith("pi2: error: --track") and len(p.stderr.splitlines()) == 1
        assert not out.exists()
    # without --out the run has its default directory, and the tracker follows that one
    p = pi2("run", "--task", TASK, "-U", "1", "-K", "4", "--reuse", "2", "--track", "tensorboard", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert any((tmp_path / "runs").glob("*/tb/events.out.tfevents.*")), sorted(tmp_path.rglob("*"))
    p = pi2("learner", "--connect", "tcp/127.0.0.1:9", "--task", TASK, "-U", "1", "-K", "4", "--seed", "0",
            "--out", str(out), "--track", "tensorboard:", "--no-progress")
    assert p.returncode == 2 and p.stderr.startswith("pi2: error: --track") and not out.exists()


def test_missing_extra_says_how_to_install_it(tmp_path):
    """With mlflow not importable (a stand-in package that fails on import, first on the path) the
    command stops with the install hint, before it writes anything."""
    import os

    stub = tmp_path / "stub" / "mlflow"
    stub.mkdir(parents=True)
    (stub / "__init__.py").write_text("raise ImportError('No module named mlflow')\n")
    env = dict(os.environ, PYTHONPATH=str(stub.parent))
    out = tmp_path / "run"
    p = pi2("local", "--task", TASK, "--workers", "1", "-U", "1", "-K", "4", "--seed", "0", "--out", str(out),
            "--track", "mlflow", env=env)
    assert p.returncode == 2
    assert p.stderr.strip() == "pi2: error: --track mlflow needs mlflow: pip install -e '.[track]'"
    assert not out.exists()


def test_a_mujoco_run_gets_its_video(tmp_path):
    """A task with a MuJoCo scene: the GIF of the final rollout (pi2 render's) is among the images."""
    out = tmp_path / "run"
    p = pi2("run", "--task", "viapoint-2", "-U", "1", "-K", "3", "--reuse", "1", "--out", str(out),
            "--track", "tensorboard")
    assert p.returncode == 0, p.stderr
    _, _, images = tb_scalars(out / "tb")
    gif = images["video/rollout"][0]
    assert gif[:6] in (b"GIF89a", b"GIF87a") and gif.count(b"\x21\xf9\x04") > 10  # a graphic control block per frame
