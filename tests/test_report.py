"""``pi2 report``: the page of a real run (and a compare directory), opened in headless Chromium — a
screenshot is taken, and the page's DOM after load says that its figures show (every <img> decoded
with a natural width, the worker timeline drawn with one bar per assignment of rollouts.csv)."""

import csv
import html
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

PI2 = str(Path(sys.executable).with_name("pi2"))
TASK = "viapoint-kin-2"
# marks every image once the page has loaded: data-shown="1" when it decoded to a picture
PROBE = """<script>
window.addEventListener('load', () => {
  for (const img of document.images) img.dataset.shown = (img.complete && img.naturalWidth > 0) ? '1' : '0';
  document.body.dataset.probed = String(document.images.length);
});
</script>"""


def pi2(*args, timeout=180):
    return subprocess.run([PI2, *args], capture_output=True, text=True, timeout=timeout)


def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        msg = "headless Chromium is needed: apt-get install chromium (.ci/run installs it)"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return exe


def browse(page: Path, tmp: Path, *, screenshot: Path | None = None) -> str:
    """Chromium headless on ``page``: a screenshot, or the DOM after load (``--dump-dom``)."""
    args = [chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
            f"--user-data-dir={tmp / 'chromium-profile'}", "--no-first-run", "--virtual-time-budget=5000"]
    if screenshot is not None:
        args += ["--window-size=1200,2000", f"--screenshot={screenshot}"]
    else:
        args += ["--dump-dom"]
    p = subprocess.run([*args, page.resolve().as_uri()], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    return p.stdout


def probed_dom(report: Path, tmp: Path) -> str:
    probe = tmp / "probe.html"
    probe.write_text(report.read_text().replace("</body>", PROBE + "</body>"))
    dom = browse(probe, tmp)
    assert 'data-probed="' in dom, "the page did not finish loading"
    return dom


def tickets(rollouts_csv: Path) -> set:
    with open(rollouts_csv, newline="") as f:
        return {(r["worker"], r["start"], r["end"]) for r in csv.DictReader(f)}


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "run"
    p = pi2("local", "--task", TASK, "--workers", "2", "-U", "3", "-K", "4", "--seed", "2", "--out", str(out),
            "--no-progress")
    assert p.returncode == 0, p.stderr
    return out


def test_report_of_a_local_run_shows_its_figures_in_chromium(local_run, tmp_path):
    report = tmp_path / "report.html"
    p = pi2("report", str(local_run), "--out", str(report))
    assert p.returncode == 0, p.stderr
    page = report.read_text()
    # self-contained: every image is inside the page, nothing is fetched
    srcs = re.findall(r'<img[^>]*\ssrc="([^"]*)"', page)
    assert len(srcs) >= 2 and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert not re.search(r'(?:src|href)="(?:https?:)?//', page)

    shot = tmp_path / "shot.png"
    browse(report, tmp_path, screenshot=shot)
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 10_000

    dom = probed_dom(report, tmp_path)
    shown = re.findall(r'<img[^>]*data-shown="(\d)"', dom)
    assert shown == ["1"] * len(srcs)  # every figure decoded to a picture
    assert len(re.findall(r"<figure\b", dom)) == len(srcs)
    # the worker timeline: one bar per assignment in rollouts.csv, a lane per worker that ran any
    want = tickets(local_run / "rollouts.csv")
    bars = re.findall(r'<rect class="ticket" data-rollouts="(\d+)"', dom)
    assert len(bars) == len(want)
    with open(local_run / "rollouts.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert sum(map(int, bars)) == len(rows)
    svg = dom[dom.index('<svg class="timeline"'):dom.index("</svg>")]
    for w in {r["worker"] for r in rows}:
        assert f">{w}</text>" in svg
    assert "No faults or refusals recorded." in dom


def test_report_lists_the_faults_the_run_recorded(local_run, tmp_path):
    """The same run with faults recorded the way the learner records them (its checkpoint writer,
    rollouts.csv statuses, a restarted worker's log): each one is on the page, the failed rollout red."""
    from pi2_dist.learner import checkpoint

    d = tmp_path / "run"
    shutil.copytree(local_run, d)
    state, meta = checkpoint.load(d)
    meta.update(reassigned=3, rollbacks=1, dropped={"rate": 2},
                verify={**meta.get("verify", {}), "quarantined": {"w9": "its rollouts [1, 2] of update 1 differ"}})
    checkpoint.save(d, state, meta)
    lines = (d / "rollouts.csv").read_text().splitlines()
    head, last = lines[0], lines[-1].split(",")
    last[-1] = "diverged"
    (d / "rollouts.csv").write_text("\n".join([*lines[:-1], ",".join(last)]) + "\n")
    (d / "logs" / "worker-1-r1.log").write_text("10:00:00 pi2.worker: WARNING lost the router\n")

    report = tmp_path / "faults.html"
    assert pi2("report", str(d), "--out", str(report)).returncode == 0
    dom = probed_dom(report, tmp_path)
    table = dom[dom.index('<table class="faults">'):]
    table = html.unescape(table[:table.index("</table>")])
    assert "3 (taken back" in table and "2 × rate" in table and "w9: its rollouts [1, 2] of update 1 differ" in table
    assert f"1 × diverged on {last[2]}" in table and "worker-1-r1" in table and "rollbacks" in table
    assert len(re.findall(r'<rect class="ticket"[^>]*fill="#d0453a"', dom)) == 1
    assert "lost the router" in dom


def test_report_of_a_compare_directory(tmp_path):
    out = tmp_path / "cmp"
    p = pi2("compare", "--task", TASK, "--algos", "pi2,pibb", "--seeds", "1", "-U", "2", "-K", "4", "--reuse", "2",
            "--out", str(out), "--no-plots")
    assert p.returncode == 0, p.stderr
    assert pi2("report", str(out)).returncode == 0  # default: DIR/report.html
    dom = probed_dom(out / "report.html", tmp_path)
    assert 'data-kind="compare"' in dom
    shown = re.findall(r'<img[^>]*data-shown="(\d)"', dom)
    assert len(shown) >= 2 and set(shown) == {"1"}  # the curves and the paths of the comparison
    for algo in ("pi2", "pibb"):
        assert f"<td>{algo}</td>" in dom


@pytest.mark.parametrize("make, needle", [
    (lambda t: t / "nowhere", "no such directory"),
    (lambda t: t, "not a run or compare directory"),
])
def test_report_errors_are_one_line(tmp_path, make, needle):
    p = pi2("report", str(make(tmp_path)))
    assert p.returncode == 2 and needle in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "report.html").exists()


def test_timeline_bars_follow_the_rollouts():
    """Unit: bars from start to end on the worker's lane, in proportion to the time span."""
    from pi2_dist.experiments.report import timeline_svg

    rows = [dict(update="0", index=str(i), worker="a", start="10.0", end="11.0", status="ok") for i in range(3)]
    rows += [dict(update="1", index="0", worker="b", start="11.0", end="14.0", status="aborted")]
    svg = timeline_svg(rows, width=1040)
    bars = re.findall(r'<rect class="ticket" data-rollouts="(\d+)" x="([\d.]+)" y="(\d+)" width="([\d.]+)"[^>]*fill="([^"]+)"', svg)
    assert [(n, fill) for n, *_, fill in bars] == [("3", "#4c9a5f"), ("1", "#d0453a")]
    (_, xa, ya, wa, _), (_, xb, yb, wb, _) = bars
    assert float(wb) == pytest.approx(3 * float(wa)) and float(xb) == pytest.approx(float(xa) + float(wa))
    assert int(yb) > int(ya)
    assert np.isclose(float(wa) + float(wb), 1040 - 130 - 40)
