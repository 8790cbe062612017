"""``pi2 report DIR``: one self-contained HTML page of a run or compare directory.

Everything is inside the page: figures as ``data:`` URIs (``pi2 plot``'s PNGs: learning curves,
end-effector paths, the task's own figures), the worker timeline as inline SVG (from
``rollouts.csv``: which worker ran which rollouts when), tables for the configuration and the
faults and refusals the run recorded — no script, no style sheet or font from elsewhere, so it reads
the same offline.

Faults and refusals come from what the run directory keeps: the learner's checkpoint (rollouts
reassigned, rollbacks, messages dropped by reason, workers quarantined and why, rollouts checked),
``rollouts.csv`` (rollouts whose status is not ``ok``), ``curve.csv`` (updates that used fewer
rollouts than K), ``run.json`` (updates skipped) and the logs under ``logs/`` (worker restarts, and
their WARNING and ERROR lines).
"""

from __future__ import annotations

import base64
import csv
import datetime as _dt
import html
import json
import math
import tempfile
from collections import Counter, defaultdict
from pathlib import Path

from .plots import is_compare_dir, is_run_dir, load_compare, plot_dirs, _run_meta

#: rollouts.csv rows drawn one by one up to this many tickets (beyond: the first ones, and a note)
TIMELINE_MAX = 20000
LOG_LINES_MAX = 40
_STATUS_COLOR = {"ok": "#4c9a5f"}
_BAD_COLOR = "#d0453a"
_LANE_COLORS = ("#4c78a8", "#72b7b2", "#54a24b", "#eeca3b", "#b279a2", "#9d755d", "#ff9da6", "#bab0ac")

_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:2em auto;max-width:1100px;padding:0 1em;color:#222}
h1{font-size:1.5em;margin-bottom:.2em} h2{font-size:1.2em;border-bottom:1px solid #ddd;padding-bottom:.2em;margin-top:1.8em}
h3{font-size:1.05em} .sub{color:#666;margin-top:0}
table{border-collapse:collapse;margin:.5em 0;font-size:.9em} td,th{border:1px solid #ddd;padding:.25em .6em;text-align:left}
th{background:#f4f4f4} td.num{text-align:right;font-variant-numeric:tabular-nums}
figure{display:inline-block;margin:.5em 1em .5em 0;vertical-align:top} figure img{max-width:100%;border:1px solid #eee}
figcaption{font-size:.85em;color:#555;text-align:center} .ok{color:#2e7d32} .bad{color:#c62828}
pre{background:#f7f7f7;padding:.6em;overflow-x:auto;font-size:.8em;max-height:24em}
details{margin:.4em 0} summary{cursor:pointer}
"""


def _e(x) -> str:
    return html.escape(str(x), quote=True)


def _fmt(v) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return "NaN"
        return f"{v:.6g}"
    if isinstance(v, (list, tuple, dict)) and not v:
        return "—"
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    if isinstance(v, dict):
        return ", ".join(f"{k}={_fmt(x)}" for k, x in v.items())
    return str(v)


def _table(rows: list[tuple], head: tuple | None = None, cls: str = "") -> str:
    out = [f'<table class="{cls}">' if cls else "<table>"]
    if head:
        out.append("<tr>" + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr>")
    for r in rows:
        out.append("<tr>" + "".join(
            f'<td class="num">{_e(_fmt(c))}</td>' if isinstance(c, (int, float)) and not isinstance(c, bool)
            else f"<td>{_e(_fmt(c))}</td>" for c in r) + "</tr>")
    out.append("</table>")
    return "".join(out)


def _figure(path: Path, caption: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    mime = "image/gif" if path.suffix.lower() == ".gif" else "image/png"
    return (f'<figure class="plot"><img src="data:{mime};base64,{data}" alt="{_e(caption)}">'
            f"<figcaption>{_e(caption)}</figcaption></figure>")


def _read_csv(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        text = f.read()
    if text and not text.endswith("\n"):  # a row being written now
        text = text[: text.rfind("\n") + 1]
    return list(csv.DictReader(text.splitlines()))


def _float(v: str) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def checkpoint_meta(d: Path) -> dict:
    """The learner's bookkeeping in ``checkpoint.npz`` ({} without one)."""
    path = d / "checkpoint.npz"
    if not path.is_file():
        return {}
    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as z:
            return json.loads(str(z["learner_meta"])) if "learner_meta" in z.files else {}
    except (OSError, ValueError, KeyError):
        return {}


# --- the worker timeline ---------------------------------------------------------------------------
def timeline_svg(rows: list[dict[str, str]], *, width: int = 1000) -> str:
    """Inline SVG: one lane per worker, one bar per ticket (rollouts with the same worker, start and
    end are one assignment), green when its rollouts are ``ok``, red otherwise; time from the first
    start. ``data-rollouts`` on each bar counts its rollouts."""
    tickets: dict[tuple, list] = {}
    for r in rows:
        start, end = _float(r.get("start")), _float(r.get("end"))
        if not (math.isfinite(start) and math.isfinite(end)):
            continue
        key = (r.get("worker", "?"), start, end)
        t = tickets.setdefault(key, [0, set(), set()])
        t[0] += 1
        t[1].add(r.get("status", ""))
        t[2].add(r.get("update", ""))
    if not tickets:
        return ""
    keys = sorted(tickets, key=lambda k: (k[1], k[0]))
    note = ""
    if len(keys) > TIMELINE_MAX:
        note = f"<p>the first {TIMELINE_MAX} of {len(keys)} assignments drawn</p>"
        keys = keys[:TIMELINE_MAX]
    workers = sorted({k[0] for k in keys})
    t0 = min(k[1] for k in keys)
    t1 = max(k[2] for k in keys)
    span = max(t1 - t0, 1e-9)
    left, lane, top = 130, 22, 10
    plot_w = width - left - 40
    height = top + lane * len(workers) + 40
    y_of = {w: top + i * lane for i, w in enumerate(workers)}
    parts = [f'<svg class="timeline" xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
             f'viewBox="0 0 {width} {height}" role="img" aria-label="worker timeline">',
             f'<rect x="0" y="0" width="{width}" height="{height}" fill="#fff"/>']
    for i, w in enumerate(workers):
        y = y_of[w]
        parts.append(f'<rect x="{left}" y="{y}" width="{plot_w}" height="{lane - 4}" fill="{"#f6f6f6" if i % 2 else "#fbfbfb"}"/>')
        parts.append(f'<text x="{left - 6}" y="{y + lane / 2 + 1}" font-size="11" text-anchor="end" '
                     f'dominant-baseline="middle">{_e(w)}</text>')
    for k in keys:
        n, statuses, updates = tickets[k]
        w, s, e = k
        x = left + (s - t0) / span * plot_w
        bw = max((e - s) / span * plot_w, 0.8)
        bad = statuses - {"ok"}
        color = _BAD_COLOR if bad else _STATUS_COLOR["ok"]
        ups = ",".join(sorted(updates, key=lambda u: int(u) if u.lstrip("-").isdigit() else 0))
        title = (f"{w}: {n} rollout{'s' if n != 1 else ''} of update {ups}, {s - t0:.3f}–{e - t0:.3f} s"
                 + (f", {', '.join(sorted(bad))}" if bad else ""))
        parts.append(f'<rect class="ticket" data-rollouts="{n}" x="{x:.2f}" y="{y_of[w] + 2}" width="{bw:.2f}" '
                     f'height="{lane - 8}" fill="{color}" fill-opacity="0.8"><title>{_e(title)}</title></rect>')
    # time axis
    ya = top + lane * len(workers) + 6
    parts.append(f'<line x1="{left}" y1="{ya}" x2="{left + plot_w}" y2="{ya}" stroke="#555"/>')
    for i in range(6):
        x = left + i * plot_w / 5
        parts.append(f'<line x1="{x:.1f}" y1="{ya}" x2="{x:.1f}" y2="{ya + 4}" stroke="#555"/>')
        parts.append(f'<text x="{x:.1f}" y="{ya + 16}" font-size="10" text-anchor="middle">{span * i / 5:.3g} s</text>')
    parts.append("</svg>")
    return note + "".join(parts)


def _worker_table(rows: list[dict[str, str]]) -> str:
    per: dict[str, Counter] = defaultdict(Counter)
    busy: dict[str, set] = defaultdict(set)
    for r in rows:
        w = r.get("worker", "?")
        per[w][r.get("status", "")] += 1
        busy[w].add((_float(r.get("start")), _float(r.get("end"))))
    statuses = sorted({s for c in per.values() for s in c})
    out = []
    for w in sorted(per):
        secs = sum(e - s for s, e in busy[w] if math.isfinite(s) and math.isfinite(e))
        out.append((w, sum(per[w].values()), *[per[w][s] for s in statuses], round(secs, 3)))
    return _table(out, ("worker", "rollouts", *[f"status {s}" for s in statuses], "busy [s]"))


# --- faults and refusals ----------------------------------------------------------------------------
def faults(d: Path, *, rollouts: int | None = None) -> list[tuple[str, str]]:
    """``(what, detail)`` of everything the run directory recorded going wrong (empty: nothing)."""
    out: list[tuple[str, str]] = []
    meta = checkpoint_meta(d)
    if meta:
        if meta.get("reassigned"):
            out.append(("rollouts reassigned", f"{meta['reassigned']} (taken back from lost, stalled or declining workers)"))
        if meta.get("rollbacks"):
            out.append(("rollbacks", f"{meta['rollbacks']} (updates replayed without a quarantined worker's results)"))
        for reason, n in sorted((meta.get("dropped") or {}).items()):
            out.append(("messages dropped", f"{n} × {reason}"))
        verify = meta.get("verify") or {}
        for w, why in sorted((verify.get("quarantined") or {}).items()):
            out.append(("worker quarantined", f"{w}: {why}"))
        if verify.get("mismatches"):
            out.append(("verification mismatches", str(verify["mismatches"])))
    bad = Counter((r.get("worker", "?"), r.get("status", "")) for r in _read_csv(d / "rollouts.csv")
                  if r.get("status", "ok") != "ok")
    for (w, s), n in sorted(bad.items()):
        out.append(("rollouts not ok", f"{n} × {s} on {w}"))
    if rollouts:
        curve = _read_csv(d / "curve.csv")
        for r in curve[:-1]:  # the last row evaluates θ_U and updates nothing
            if r.get("n_used", "") != "" and _float(r["n_used"]) < rollouts:
                out.append(("update used fewer rollouts", f"update {r['update']}: {r['n_used']} of {rollouts}"))
    try:
        run = json.loads((d / "run.json").read_text()) if (d / "run.json").is_file() else {}
    except ValueError:
        run = {}
    if run.get("skipped_updates"):
        out.append(("updates skipped", f"{run['skipped_updates']} (no usable rollout)"))
    logs = d / "logs"
    if logs.is_dir():
        for f in sorted(logs.glob("worker-*-r*.log")):
            out.append(("worker restarted", f.stem))
    return out


def log_lines(d: Path) -> list[tuple[str, str]]:
    """``(file, line)`` of the WARNING, ERROR and traceback lines of the logs under ``d/logs``."""
    out = []
    logs = d / "logs"
    if not logs.is_dir():
        return out
    for f in sorted(logs.glob("*.log")):
        try:
            for line in f.read_text(errors="replace").splitlines():
                if any(w in line for w in ("WARNING", "ERROR", "CRITICAL", "Traceback", "warning:", "error:")):
                    out.append((f.name, line.rstrip()))
        except OSError:
            continue
    return out


def _faults_section(d: Path, rollouts: int | None) -> str:
    items = faults(d, rollouts=rollouts)
    lines = log_lines(d)
    body = []
    if items:
        body.append(_table(items, ("what", "detail"), cls="faults"))
    else:
        body.append('<p class="ok">No faults or refusals recorded.</p>')
    if lines:
        shown = lines[-LOG_LINES_MAX:]
        body.append(f"<details><summary>{len(lines)} warning/error log line{'s' if len(lines) != 1 else ''}"
                    f"{f' (the last {LOG_LINES_MAX})' if len(lines) > LOG_LINES_MAX else ''}</summary><pre>"
                    + "\n".join(_e(f"{f}: {ln}") for f, ln in shown) + "</pre></details>")
    return "".join(body)


# --- sections -------------------------------------------------------------------------------------
def _config_rows(d: Path) -> list[tuple[str, object]]:
    if (d / "config.toml").is_file():
        import tomllib

        try:
            doc = tomllib.loads((d / "config.toml").read_text())
        except (OSError, ValueError):
            doc = {}
        rows = []
        for table, body in doc.items():
            if isinstance(body, dict):
                rows += [(k if table == "run" else f"{table}.{k}", v) for k, v in body.items()]
            else:
                rows.append((table, body))
        return rows
    meta = _run_meta(d)
    rows = [(k, v) for k, v in meta.items() if k != "settings" and not isinstance(v, (dict, list))]
    rows += [(f"opt.{k}", v) for k, v in (meta.get("settings") or {}).items()]
    return rows


def _summary_rows(rows: list[dict[str, str]]) -> list[tuple[str, object]]:
    if not rows:
        return []
    first, last = rows[0], rows[-1]
    out = [("updates", int(_float(last["update"]))), ("rollouts", int(_float(last.get("rollouts", "nan")) or 0)),
           ("cost of θ₀", _float(first["cost"])), ("final cost", _float(last["cost"]))]
    if "via_error" in last:
        out += [("via-point error of θ₀ [cm]", 100 * _float(first["via_error"])),
                ("final via-point error [cm]", 100 * _float(last["via_error"]))]
    if last.get("wall", "") != "":
        out.append(("wall time [s]", _float(last["wall"])))
    return out


def _figures(d: Path, tmp: Path) -> list[tuple[Path, str]] | str:
    """``pi2 plot``'s figures of ``d`` with their captions, or why there are none (text)."""
    try:
        files = plot_dirs([d], tmp)
    except ImportError:  # matplotlib: pi2 report says so before it starts
        raise
    except Exception as e:  # noqa: BLE001 - a task that is not installed here still gets its page
        return f"no figures: {type(e).__name__}: {e}"
    return [(Path(f), Path(f).relative_to(tmp).as_posix()) for f in files if Path(f).is_file()]


def _figures_section(d: Path, tmp: Path) -> str:
    figs = _figures(d, tmp)
    if isinstance(figs, str):
        return f"<h2>Figures</h2><p>{_e(figs)}</p>"
    return "<h2>Figures</h2>" + ("".join(_figure(p, c) for p, c in figs) or "<p>none</p>")


def _run_body(d: Path, tmp: Path) -> str:
    rows = _read_csv(d / "curve.csv")
    meta = _run_meta(d)
    k = meta.get("rollouts") or (meta.get("settings") or {}).get("n_rollouts")
    parts = ["<h2>Summary</h2>", _table(_summary_rows(rows))]
    parts.append(_figures_section(d, tmp))
    parts.append("<h2>Configuration</h2>" + _table(_config_rows(d), ("setting", "value")))
    ro = _read_csv(d / "rollouts.csv")
    parts.append("<h2>Workers</h2>")
    if ro:
        parts.append("<p>Each bar is one assignment (a ticket of rollouts) on the worker of its lane, "
                     "from its start to its end; red: a rollout in it was not ok. Hover a bar for details.</p>")
        parts.append(timeline_svg(ro) + _worker_table(ro))
    else:
        parts.append("<p>No rollouts.csv: the rollouts ran in the learner's process.</p>")
    parts.append("<h2>Faults and refusals</h2>" + _faults_section(d, int(k) if isinstance(k, (int, float)) else None))
    return "".join(parts)


def _compare_body(d: Path, tmp: Path) -> str:
    doc = load_compare(d)
    parts = ["<h2>Summary</h2>"]
    rows = []
    for algo, a in doc["algos"].items():
        r1, r2 = a["rollouts_to_threshold"], a["rollouts_to_stay"]
        v, c = a["final_via_error"], a["final_cost"]
        rows.append((algo, "—" if r1["median"] is None else r1["median"], f"{r1['reached']}/{r1['of']}",
                     "—" if r2["median"] is None else r2["median"],
                     "—" if c["mean"] is None else f"{c['mean']:.4g} ± {c['std']:.3g}",
                     "—" if v["mean"] is None else f"{100 * v['mean']:.3g} ± {100 * v['std']:.3g}",
                     a["wall_s"]["mean"]))
    thr = doc.get("threshold", {})
    parts.append(f"<p>rollouts until the {_e(thr.get('metric', 'via_error'))} is below {_e(thr.get('value'))} "
                 "(median over seeds), final cost and via-point error (mean ± std over seeds), wall time per run</p>")
    parts.append(_table(rows, ("algorithm", "first hit", "seeds reached", "stays below", "final cost",
                               "final via error [cm]", "wall per run [s]")))
    parts.append(_figures_section(d, tmp))
    cfg = doc.get("config", {})
    parts.append("<h2>Configuration</h2>" + _table([(k, v) for k, v in cfg.items() if k != "out"], ("setting", "value")))
    shared = [r for algo, a in doc["algos"].items() for seed in a["seeds"]
              for r in _read_csv(d / algo / f"seed{seed}" / "rollouts.csv")]
    if shared:
        parts.append("<h2>Workers</h2><p>The rollouts of every run on the shared workers, one bar per "
                     "assignment; red: a rollout in it was not ok. Each run's own timeline is under Runs.</p>")
        parts.append(timeline_svg(shared) + _worker_table(shared))
    parts.append("<h2>Runs</h2>")
    for algo, a in doc["algos"].items():
        parts.append(f"<h3>{_e(algo)}</h3>" + _table(sorted(a.get("settings", {}).items()), ("setting", "value")))
        for seed in a["seeds"]:
            sd = d / algo / f"seed{seed}"
            ro = _read_csv(sd / "rollouts.csv")
            items = faults(sd, rollouts=a.get("settings", {}).get("n_rollouts"))
            label = f"{algo} seed {seed}: {len(items)} fault{'s' if len(items) != 1 else ''} or refusal{'s' if len(items) != 1 else ''}"
            inner = [_table(_summary_rows(_read_csv(sd / "curve.csv")))]
            if ro:
                inner.append(timeline_svg(ro) + _worker_table(ro))
            inner.append(_faults_section(sd, a.get("settings", {}).get("n_rollouts")))
            parts.append(f"<details><summary>{_e(label)}</summary>{''.join(inner)}</details>")
    logs = d / "logs"
    if logs.is_dir():
        parts.append("<h2>Faults and refusals of the shared workers</h2>" + _faults_section(d, None))
    return "".join(parts)


def build_report(d: Path) -> str:
    """The HTML page of run or compare directory ``d`` (ValueError if it is neither)."""
    d = Path(d)
    if is_compare_dir(d):
        kind, title = "compare", f"{load_compare(d).get('task', '?')}: comparison"
    elif is_run_dir(d):
        kind, title = "run", f"{_run_meta(d).get('task', 'run')}: {_run_meta(d).get('algo', 'pi2')} run"
    else:
        raise ValueError(f"{d}: not a run or compare directory (no curve.csv or compare.json)")
    with tempfile.TemporaryDirectory(prefix="pi2-report-") as tmp:
        body = _compare_body(d, Path(tmp)) if kind == "compare" else _run_body(d, Path(tmp))
    when = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\"><title>{_e(title)}</title>"
            f"<style>{_CSS}</style></head><body data-kind=\"{kind}\">"
            f"<h1>{_e(title)}</h1><p class=\"sub\">{_e(d.resolve())} — report made {when}</p>"
            f"{body}</body></html>\n")


def write_report(d: Path, out: Path) -> Path:
    page = build_report(d)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(page, encoding="utf-8")
    tmp.replace(out)
    return out
