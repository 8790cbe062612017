"""A complete pi2-dist worker written from docs/protocol.md and the task card alone: numpy + msgpack + zenoh.

    python docs/examples/worker.py --connect tcp/127.0.0.1:7447 --id my-worker [--threads 2]

It serves every run on the network whose task card it understands (execution ``planar-arm-kinematic``, or
``mujoco-position-servo`` and ``mujoco-gain-schedule`` when the ``mujoco`` package is installed; cost ``viapoint`` or ``phantom-gains``),
asks the learner for the explicit θ+ε of its rollouts (``noise=params``), takes its first-wave tickets from
the job (``waves=1``) and the others from ``assign`` messages, fetches a job it missed (it joined
mid-update, or an assignment came before its job) from the job queryable, declines what it cannot run,
and withdraws its token on SIGTERM or Ctrl-C. Zenoh callbacks only decode and queue; rollouts run on
``--threads`` threads of their own. Nothing here imports pi2_dist.
"""

from __future__ import annotations

import argparse
import collections
import hashlib
import queue
import re
import signal
import sys
import threading
import time

import msgpack
import numpy as np
import zenoh

PREFIX = "pi2/v1"
CARD_VERSION = 1
JOBS_KEPT = 8  # jobs kept by digest (a check may name an update a few behind the newest)
COSTS = ("viapoint", "phantom-gains")
MAX_BYTES = 64 << 20


def executions() -> tuple[str, ...]:
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return ("planar-arm-kinematic",)
    return ("planar-arm-kinematic", "mujoco-position-servo", "mujoco-gain-schedule")


def digest(b: bytes) -> str:
    return hashlib.blake2b(b, digest_size=16).hexdigest()


def arr(a) -> dict:
    a = np.ascontiguousarray(a, "<f8")
    return {"dtype": "<f8", "shape": list(a.shape), "bytes": a.tobytes()}


def unarr(d) -> np.ndarray:
    if not isinstance(d, dict) or d.get("dtype") != "<f8":
        raise ValueError("not an array map")
    return np.frombuffer(d["bytes"], "<f8").reshape(d["shape"])


def unpack(b: bytes, *types: str) -> dict | None:
    """A message of one of ``types``, or None for anything else (malformed messages are ignored)."""
    if len(b) > MAX_BYTES:
        return None
    try:
        m = msgpack.unpackb(b, raw=False, strict_map_key=True)
    except Exception:
        return None
    if not isinstance(m, dict) or m.get("v") != 1 or m.get("type") not in types:
        return None
    return m


NAME = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


def name(v) -> bool:
    return isinstance(v, str) and NAME.match(v) is not None


def integer(v, lo: int = 0) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= lo


def indices(v) -> bool:
    """A list of unique rollout indices (>= -1)."""
    return isinstance(v, list) and 0 < len(v) <= 100_000 and all(integer(i, -1) for i in v) and len(set(v)) == len(v)


def valid_job(j: dict) -> bool:
    """The fields of a job this worker reads, checked (docs/protocol.md, "job"); the rest is ignored."""
    try:
        theta, sigma = unarr(j["theta"]), unarr(j["sigma"])
    except Exception:
        return False
    return (all(name(j.get(k)) for k in ("run", "epoch", "task")) and integer(j.get("update"))
            and theta.ndim == 2 and sigma.shape == theta.shape[:1] and indices(j.get("indices"))
            and isinstance(j.get("assign") or [], list))


def valid_assign(a: dict) -> bool:
    return (all(name(a.get(k)) for k in ("run", "epoch", "worker")) and integer(a.get("update"))
            and integer(a.get("ticket")) and indices(a.get("indices")) and isinstance(a.get("job"), str)
            and isinstance(a.get("deadline"), (int, float)) and not isinstance(a.get("deadline"), bool))


# --- the task, from its card (docs/protocol.md, "The task card") ---------------------------------------
class Model:
    """The DMP, the execution and the cost of one card."""

    def __init__(self, card: dict) -> None:
        d = card["dmp"]
        self.card, self.N, self.D = card, card["n_steps"], card["n_dof"]
        self.dt, self.tau = float(card["dt"]), float(d["tau"])
        self.y0, self.goal = np.array(d["y0"], float), np.array(d["goal"], float)
        self.az, self.bz = np.array(d["alpha_z"], float), np.array(d["beta_z"], float)
        self.g = np.array(d["basis"], float)  # (N,B)
        self.scale = np.array(d["forcing_scale"], float)
        self.ex, self.cost = card["execution"], card["cost"]
        self.P = self.cost["params"]
        if self.ex["kind"].startswith("mujoco-"):
            import mujoco

            self.models = [mujoco.MjModel.from_xml_string(x) for x in self.ex["mjcf"]]

    def integrate(self, p: np.ndarray):
        """θ+ε ``(n,N,D,B)`` → y, ẏ, ÿ ``(n,N,D)``: the docs' reference loop, operation for operation."""
        f = np.sum(np.ascontiguousarray(p * self.g[None, :, None, :]), axis=-1) * self.scale
        n = p.shape[0]
        y, z = np.broadcast_to(self.y0, (n, self.D)).copy(), np.zeros((n, self.D))
        Y, YD, YDD = (np.empty((n, self.N, self.D)) for _ in range(3))
        for t in range(self.N):
            zd = (self.az * (self.bz * (self.goal - y) - z) + f[:, t]) / self.tau
            z = z + zd * self.dt
            yd = z / self.tau
            y = y + yd * self.dt
            Y[:, t], YD[:, t], YDD[:, t] = y, yd, zd / self.tau
        return Y, YD, YDD

    def rollouts(self, p: np.ndarray):
        """q (n,N), phi (n,), status, metrics of the rollouts with parameters ``p``."""
        y, yd, ydd = self.integrate(p)
        with np.errstate(all="ignore"):
            if self.ex["kind"] == "planar-arm-kinematic":
                signals, ok = self.kinematic(y, ydd)
            elif self.ex["kind"] == "mujoco-position-servo":
                signals, ok = self.position_servo(y)
            else:
                signals, ok = self.gain_schedule(y, yd)
            q, phi, mets = self.viapoint(signals) if self.cost["kind"] == "viapoint" else self.phantom(signals)
        ok &= np.all(np.isfinite(q), axis=1) & np.isfinite(phi)
        q, phi = np.where(ok[:, None], q, 0.0), np.where(ok, phi, 0.0)
        mets = {k: np.where(ok & np.isfinite(v), v, np.nan) for k, v in mets.items()}
        return q, phi, ["ok" if o else "diverged" for o in ok], mets

    def kinematic(self, y, ydd):
        absolute = np.add.accumulate(y, axis=-1)
        ee = np.empty(y.shape[:-1] + (2,))
        ee[..., 0] = np.cos(absolute).sum(-1) * self.ex["params"]["link"]
        ee[..., 1] = np.sin(absolute).sum(-1) * self.ex["params"]["link"]
        ok = np.isfinite(y).all(axis=(1, 2)) & np.isfinite(ydd).all(axis=(1, 2))
        return {"qacc": ydd, "ee": ee}, ok

    def viapoint(self, s):
        P, k = self.P, self.P["via_step"]
        err = np.square(s["ee"][:, k] - np.array(P["via_point"])).sum(-1)
        q = P["acc_weight"] * (np.array(P["dof_weights"]) * np.square(s["qacc"])).sum(-1)
        q[:, k] += P["via_weight"] * err
        return q, np.zeros(q.shape[0]), {"via_error": np.sqrt(err)}

    def simulate(self, m, u: np.ndarray, sensor: str):
        """One rollout of controls ``u (S, nu)`` in MuJoCo model ``m`` from rest at ``initial_qpos``:
        ``qpos, qvel (N, nv)`` after each policy step, the sensor at those states ``(N, dim)``, ok."""
        import mujoco

        r, S = self.ex["substeps"], u.shape[0]
        adr = m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, sensor)]
        dim = m.sensor_dim[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, sensor)]
        qpos, qvel, sens = np.empty((self.N, m.nq)), np.empty((self.N, m.nv)), np.empty((self.N, dim))
        d = mujoco.MjData(m)
        d.qpos[:] = self.ex["initial_qpos"]
        ok, t_prev = True, d.time
        for t in range(S + 1):  # one step more: the sensors of step t+1 are those of the state after step t
            if ok:
                d.ctrl[:] = u[min(t, S - 1)]
                mujoco.mj_step(m, d)
                ok = not d.warning.number.any() and d.time > t_prev and bool(
                    np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all() and np.isfinite(d.sensordata).all())
                t_prev = d.time
            if t % r == r - 1 and t < S:
                qpos[t // r], qvel[t // r] = d.qpos, d.qvel
            if t % r == 0 and t > 0:
                sens[t // r - 1] = d.sensordata[adr:adr + dim]
        return qpos, qvel, sens, ok

    def position_servo(self, y):
        """``mujoco-position-servo``: targets interpolated between policy samples, signals qacc and ee."""
        m = self.models[0]
        n, r = y.shape[0], self.ex["substeps"]
        prev = np.concatenate([np.broadcast_to(self.y0, (n, 1, self.D)), y[:, :-1]], axis=1)
        w = (np.arange(1, r + 1) / r)[None, None, :, None]
        u = ((1.0 - w) * prev[:, :, None] + w * y[:, :, None]).reshape(n, self.N * r, self.D)
        qacc, ee = np.empty((n, self.N, m.nv)), np.empty((n, self.N, 2))
        ok = np.ones(n, bool)
        for k in range(n):
            _, qvel, sens, ok[k] = self.simulate(m, u[k], self.ex["params"]["end_effector_sensor"])
            prev_v = np.concatenate([np.zeros((1, m.nv)), qvel[:-1]])
            qacc[k] = (qvel - prev_v) / (r * float(m.opt.timestep))
            ee[k] = sens[:, :2]
        qacc[~ok], ee[~ok] = np.nan, np.nan
        return {"qacc": qacc, "ee": ee}, ok

    def gain_schedule(self, y, yd):
        xp = self.ex["params"]
        kp = 10.0 ** np.clip(y[..., 3:], xp["log_kp_min"], xp["log_kp_max"])
        y0, yd0 = np.nan_to_num(y, nan=0.0, posinf=0.0, neginf=0.0), np.nan_to_num(yd, nan=0.0, posinf=0.0, neginf=0.0)
        kp0 = 10.0 ** np.clip(y0[..., 3:], xp["log_kp_min"], xp["log_kp_max"])
        kd0 = xp["xi"] * np.sqrt(kp0)
        ff = kp0 * y0[..., :3] + kd0 * yd0[..., :3]
        r = self.ex["substeps"]
        u = np.repeat(np.stack([ff, kp0, kd0], axis=-1).reshape(y.shape[0], self.N, 9), r, axis=1)
        n, C = y.shape[0], len(self.models)
        tip, qvel = np.empty((n, self.N, C, 3)), np.empty((n, self.N, C, 3))
        ok = np.isfinite(y).all(axis=(1, 2)) & np.isfinite(yd).all(axis=(1, 2))
        for c, m in enumerate(self.models):
            for k in range(n):
                _, qvel[k, :, c], tip[k, :, c], fine = self.simulate(m, u[k], xp["tip_sensor"])
                ok[k] &= fine
        return {"tip": tip, "qvel": qvel, "kp": kp}, ok

    def phantom(self, s):
        P, k = self.P, self.P["via_step"]
        tip, qvel, kp = s["tip"], s["qvel"], s["kp"]
        via, goal_pt, window = np.array(P["via_point"]), np.array(P["goal_point"]), np.array(P["window"], bool)
        q = P["w_gain"] * np.sum(kp, axis=-1) / P["kp_max"]
        q[:, k] += P["w_via"] * np.sum((tip[:, k] - via) ** 2, axis=-1).mean(axis=-1)
        goal = np.sum((tip[:, -1] - goal_pt) ** 2, axis=-1).mean(axis=-1)
        phi = P["w_goal"] * goal + P["w_goal_vel"] * np.sum(qvel[:, -1] ** 2, axis=-1).mean(axis=-1)
        dist = np.linalg.norm(tip[:, k] - via, axis=-1)
        return q, phi, {"via_error": dist.mean(axis=-1), "via_error_max": dist.max(axis=-1),
                        "goal_error": np.linalg.norm(tip[:, -1] - goal_pt, axis=-1).mean(axis=-1),
                        "gain_ratio": row_means(kp[:, window]) / row_means(kp[:, ~window]),
                        "mean_gain": row_means(kp)}


def row_means(a):
    """Each rollout's mean over its own values in C order: the same bits alone as in any batch."""
    return np.array([r.mean() for r in np.ascontiguousarray(a).reshape(len(a), -1)])


def understood(card: dict | None) -> str:
    """Why this worker cannot run a card ("" if it can)."""
    if card is None:
        return "no task card from the learner"
    if card.get("card_version") != CARD_VERSION:
        return f"card_version {card.get('card_version')!r} is not {CARD_VERSION}"
    if card.get("execution", {}).get("kind") not in executions():
        return f"execution {card.get('execution', {}).get('kind')!r} not implemented here"
    if card.get("cost", {}).get("kind") not in COSTS:
        return f"cost {card.get('cost', {}).get('kind')!r} not implemented here"
    return ""


# --- the protocol ---------------------------------------------------------------------------------------
class Worker:
    def __init__(self, session: zenoh.Session, me: str, *, kind: str = "sim", concurrency: int = 64,
                 threads: int = 1, waves: bool = True, tasks: tuple[str, ...] = ()) -> None:
        self.s, self.me, self.kind, self.concurrency, self.threads, self.waves = (
            session, me, kind, concurrency, threads, waves)
        self.tasks = tasks
        self.work: queue.Queue = queue.Queue()
        self.lock = threading.Lock()
        self.jobs: collections.OrderedDict[str, dict] = collections.OrderedDict()  # digest -> job
        self.first: set[tuple] = set()  # (run, epoch, update) whose first broadcast was seen
        self.newest: dict[tuple, int] = {}  # (run, epoch) -> newest update run
        self.cards: dict[tuple, dict | None] = {}  # (run, task) -> its card (None: none answered)
        self.models: dict[str, Model] = {}  # run -> the model of its card
        self.pubs: dict[str, zenoh.Publisher] = {}
        self.stop = threading.Event()

    # Zenoh callbacks: decode and queue only, never raise
    def on_job(self, sample: zenoh.Sample) -> None:
        try:
            b = sample.payload.to_bytes()
            j = self.remember(b)
            if j is None:
                return
            run = (j["run"], j["epoch"], j["update"])
            with self.lock:
                fresh = run not in self.first
                self.first.add(run)
            if fresh and self.waves:
                for e in j.get("assign") or []:
                    if isinstance(e, dict) and e.get("worker") == self.me:
                        a = {**e, "run": j["run"], "epoch": j["epoch"], "update": j["update"], "job": digest(b)}
                        if valid_assign(a):
                            self.work.put(a)
        except Exception as e:  # a malformed job is ignored
            print(f"ignored a job: {e!r}", file=sys.stderr, flush=True)

    def on_assign(self, sample: zenoh.Sample) -> None:
        a = unpack(sample.payload.to_bytes(), "assign")
        if a is not None and valid_assign(a) and a["worker"] == self.me \
                and str(sample.key_expr) == f"{PREFIX}/run/{a['run']}/assign/{self.me}":
            self.work.put(a)

    def remember(self, b: bytes) -> dict | None:
        j = unpack(b, "job")
        if j is None or not valid_job(j):
            return None
        with self.lock:
            self.jobs.setdefault(digest(b), j)  # the first copy of a digest wins
            while len(self.jobs) > JOBS_KEPT:
                self.jobs.popitem(last=False)
        return j

    def get(self, key: str, payload: bytes | None = None):
        """Replies of a get to every queryable (target ALL, consolidation NONE), as bytes."""
        out = []
        for r in self.s.get(key, payload=payload, target=zenoh.QueryTarget.ALL,
                            consolidation=zenoh.ConsolidationMode.NONE, timeout=5.0):
            if r.ok is not None:
                out.append(r.ok.payload.to_bytes())
        return out

    def job_of(self, a: dict) -> dict | None:
        with self.lock:
            j = self.jobs.get(a["job"])
        if j is None:  # missed the broadcast (joined mid-update, or the assignment came first): ask
            for b in self.get(f"{PREFIX}/run/{a['run']}/job"):
                if digest(b) == a["job"]:
                    j = self.remember(b)
        if j is None or (j["run"], j["epoch"], j["update"]) != (a["run"], a["epoch"], a["update"]):
            return None
        return j

    def card_of(self, run: str, task: str) -> dict | None:
        if (run, task) not in self.cards:
            card = None
            for b in self.get(f"{PREFIX}/run/{run}/card"):
                c = unpack(b, "card")
                if c is not None and c.get("run") == run and c.get("task") == task:
                    card = c
            self.cards[(run, task)] = card
        return self.cards[(run, task)]

    def publish(self, run: str, msg: dict) -> None:
        key = f"{PREFIX}/run/{run}/result/{self.me}"
        with self.lock:
            pub = self.pubs.get(key)
            if pub is None:
                pub = self.pubs[key] = self.s.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
        pub.put(msgpack.packb(msg))

    def decline(self, a: dict, why: str) -> None:
        print(f"declining {a['run']} update {a['update']}: {why}", flush=True)
        self.publish(a["run"], {"v": 1, "type": "decline", "run": a["run"], "epoch": a["epoch"],
                                "update": a["update"], "worker": self.me, "ticket": a["ticket"],
                                "reason": why[:1000], "job": a["job"]})

    def handle(self, a: dict) -> None:
        era = (a["run"], a["epoch"])
        with self.lock:
            held = a["job"] in self.jobs
            stale = self.newest.get(era, -1) > a["update"]
        if stale and not held:
            return  # the learner moved on
        j = self.job_of(a)
        if j is None:
            return  # its job is gone (a newer one answers): the learner gives the ticket to someone else
        if not set(a["indices"]) <= set(j["indices"]):
            return self.decline(a, "the assignment's indices are not rollouts of its job")
        if self.tasks and j["task"] not in self.tasks:
            return self.decline(a, f"task {j['task']} is not served here")
        card = self.card_of(a["run"], j["task"])
        why = understood(card)
        if why:
            return self.decline(a, f"cannot run {j['task']}: {why}")
        if a["run"] not in self.models:
            self.models[a["run"]] = Model(card)
        with self.lock:
            self.newest[era] = max(self.newest.get(era, -1), a["update"])
        p = self.params(a)
        if p is None:
            return
        t0 = time.time()
        q, phi, status, mets = self.execute(a, p)
        t1 = time.time()
        n = len(a["indices"])
        self.publish(a["run"], {
            "v": 1, "type": "result", "run": a["run"], "epoch": a["epoch"], "update": a["update"], "worker": self.me,
            "ticket": a["ticket"], "indices": a["indices"], "q": arr(q), "phi": arr(phi), "status": status,
            "reason": ["" if s == "ok" else "simulation diverged" for s in status],
            "metrics": {k: arr(v) for k, v in mets.items()}, "start": arr(np.full(n, t0)), "end": arr(np.full(n, t1)),
            "job": a["job"]})

    def execute(self, a: dict, p: np.ndarray):
        return self.models[a["run"]].rollouts(p)

    def params(self, a: dict) -> np.ndarray | None:
        req = msgpack.packb({"v": 1, "type": "params_request", "run": a["run"], "epoch": a["epoch"],
                             "update": a["update"], "worker": self.me, "indices": a["indices"]})
        for b in self.get(f"{PREFIX}/run/{a['run']}/params", req):
            m = unpack(b, "params")
            if m is not None and m.get("indices") == a["indices"] and m.get("epoch") == a["epoch"]:
                return unarr(m["params"])
        return None

    def loop(self) -> None:
        while not self.stop.is_set():
            try:
                a = self.work.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self.handle(a)
            except Exception as e:  # one bad assignment never stops the worker
                print(f"assignment failed: {e!r}", file=sys.stderr, flush=True)

    def token(self) -> str:
        tasks = ",".join(self.tasks) if self.tasks else ",".join(
            f"viapoint{k}-{d}" for k in ("-kin", "") for d in (2, 10, 50)) + ",phantom-gains"
        return (f"{PREFIX}/worker/{self.me}/kind={self.kind}/concurrency={self.concurrency}/tasks={tasks}"
                f"/noise=params" + ("/waves=1" if self.waves else ""))

    def run(self) -> int:
        mine = f"{PREFIX}/worker/{self.me}/"
        for r in self.s.liveliness().get(f"{PREFIX}/worker/{self.me}/**", timeout=2.0):
            k = str(r.ok.key_expr) if r.ok is not None else ""
            if k.startswith(mine) and not any(c in k for c in "*$"):
                print(f"error: worker id {self.me} is taken on this network", file=sys.stderr, flush=True)
                return 2
        decl = [self.s.declare_subscriber(f"{PREFIX}/run/*/job", self.on_job),
                self.s.declare_subscriber(f"{PREFIX}/run/*/assign/{self.me}", self.on_assign)]
        decl.append(self.s.liveliness().declare_token(self.token()))
        for i in range(self.threads):
            threading.Thread(target=self.loop, daemon=True, name=f"rollouts-{i}").start()
        print("up:", self.me, flush=True)
        self.stop.wait()
        for d in [*reversed(decl), *self.pubs.values()]:  # the token first: the learner reassigns at once
            d.undeclare()
        print("bye:", self.me, flush=True)
        return 0


def main(argv=None, **kw) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447")
    ap.add_argument("--id", required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--tasks", default="", help="comma-separated task names (default: the ones it knows)")
    args = ap.parse_args(argv)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{args.connect}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/link/rx/max_message_size", str((64 << 20) + (64 << 10)))
    session = zenoh.open(conf)
    w = (kw.pop("cls", Worker))(session, args.id, threads=args.threads,
                                tasks=tuple(t for t in args.tasks.split(",") if t), **kw)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: w.stop.set())
    try:
        return w.run()
    finally:
        session.close()


if __name__ == "__main__":
    sys.exit(main())
