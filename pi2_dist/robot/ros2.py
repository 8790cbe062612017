"""A driver for ROS 2 arms that run the Zenoh RMW (``rmw_zenoh_cpp``), with no ROS 2 installed here.

rmw_zenoh puts every topic on a plain Zenoh key, ``<domain>/<topic>/<DDS type name>/<type hash>``, with the
message CDR-encoded (4-byte encapsulation header, then the fields), and describes the ROS graph with
liveliness tokens ``@ros2_lv/<domain>/<session>/<node id>/<entity id>/<NN|MP|MS|SS|SC>/<enclave>/<namespace>/
<node name>[/<topic>/<type>/<hash>/<qos>]`` (``/`` in names mangled to ``%``). So a driver can join the
robot's Zenoh router and talk to a ``joint_trajectory_controller`` directly:

- the topic keys (with their RIHS01 type hashes) are read from the graph's liveliness tokens, not computed;
- the driver is itself a ROS 2 node of that graph: it declares the ``NN`` token of its node, the ``MP`` token
  of its command publisher and the ``MS`` token of its joint-state subscription, in rmw_zenoh's layout
  (``ros2 node list`` / ``ros2 topic info -v`` on the robot show them), and withdraws them on :meth:`close`;
- every command carries rmw_zenoh's attachment: sequence number, source timestamp, and the publisher's GID,
  which rmw_zenoh derives from the publisher's liveliness key expression (XXH3-128 of it);
- ``execute``: one ``trajectory_msgs/msg/JointTrajectory`` with every reference sample
  (``time_from_start = (t+1)·dt``), then ``sensor_msgs/msg/JointState`` messages are recorded and
  resampled at the sample times;
- ``go_home``: a one-point trajectory to home, then wait until the joint states settle;
  ``stop``: a one-point trajectory at the current position.

Two attachment formats exist (docs/robots.md §7): the **current** one (:func:`attachment`: int64 sequence
number, int64 timestamp, then the 16-byte GID as a zenoh-serialized sequence, 33 bytes), read by rmw_zenoh
Jazzy ≥ 0.2.4, Kilted, Rolling ≥ 0.6.0 and Humble ≥ 0.1.2; and the **legacy** labelled one (77 bytes) of Jazzy
0.2.0–0.2.3, Rolling 0.3.0–0.5.0 and Humble 0.1.0–0.1.1, sent only with ``legacy_attachment=True``
(``PI2_ROS2_LEGACY_ATTACHMENT=1``). Each reads only its own format, so :meth:`Ros2Arm.prepare` looks at the
attachments of the robot's own joint-state messages and refuses to drive a robot whose rmw_zenoh uses the
other one.

Before driving an arm, ``python -m pi2_dist.robot.ros2 --connect tcp/ROBOT:7447`` (:func:`hello`) publishes a
few ``std_msgs/msg/String`` on ``/pi2_hello`` for the robot's own ``ros2 topic echo`` to print, and says which
attachment format the robot's publishers use.

Messages are (de)serialized with ``pycdr2`` (pure Python; ``pip install pycdr2`` or the ``ros2`` extra).
Tested here against a stand-in arm that decodes as rmw_zenoh does (``tests/support/ros2_standin.py``) and
byte-for-byte vectors (``tests/test_ros2_vectors.py``), **not** against a ROS 2 installation (none on this
machine). Subclass :class:`Ros2Arm` to give your robot's joint names, topics and limits; settings also come
from the environment (``PI2_ROS2_*`` below).
"""

from __future__ import annotations

import logging
import os
import re
import struct
import threading
import time
from collections.abc import Callable

import numpy as np

from pi2_dist.protocol.keys import DEFAULT_ENDPOINT

from .driver import Aborted, Reference, RobotDriver, Signals

log = logging.getLogger("pi2.robot")

LIVELINESS = "@ros2_lv"
TRAJECTORY_TYPE = "trajectory_msgs/msg/JointTrajectory"
JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"

NODE, PUBLISHER, SUBSCRIPTION, SERVICE, CLIENT = "NN", "MP", "MS", "SS", "SC"
_ENTITY_KINDS = (NODE, PUBLISHER, SUBSCRIPTION, SERVICE, CLIENT)

# rmw/types.h values, as rmw_zenoh writes them into a token's QoS field
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
DEFAULT_DEPTH = 42  # rmw_zenoh's default history depth (qos.cpp)

GID_SIZE = 16  # RMW_GID_STORAGE_SIZE
ATTACHMENT_SIZE = 8 + 8 + 1 + GID_SIZE  # 33
LEGACY_LABELS = ("sequence_number", "source_timestamp", "source_gid")
LEGACY_ATTACHMENT_SIZE = sum(1 + len(s) for s in LEGACY_LABELS) + 8 + 8 + 1 + GID_SIZE  # 77

_ROS_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _messages():
    """The ROS 2 message classes (:mod:`.ros2_msgs`, which imports pycdr2) by short name."""
    from . import ros2_msgs as m

    return {k: getattr(m, k) for k in ("Time", "Duration", "Header", "JointTrajectoryPoint", "JointTrajectory",
                                       "JointState")}


def msg(name: str):
    """A ROS 2 message class by short name (``JointTrajectory``, ``JointState``, ``Header``...)."""
    return _messages()[name]


# --- names and keys ---------------------------------------------------------------------------------
def dds_type_name(ros_type: str) -> str:
    """``trajectory_msgs/msg/JointTrajectory`` → ``trajectory_msgs::msg::dds_::JointTrajectory_``."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def mangle(name: str) -> str:
    """A ROS name in a liveliness token: every ``/`` → ``%`` (rmw_zenoh's ``mangle_name``), so the default
    namespace and enclave ``/`` become ``%``."""
    return name.replace("/", "%")


def demangle(part: str) -> str:
    return part.replace("%", "/")


def topic_key(domain: int, topic: str, ros_type: str, type_hash: str) -> str:
    """The data key of a topic: ``<domain>/<topic without leading or trailing '/'>/<DDS type>/<hash>``."""
    return f"{domain}/{topic.strip('/')}/{dds_type_name(ros_type)}/{type_hash}"


def qos_keyexpr(*, reliability: int = RELIABLE, durability: int = VOLATILE, history: int = KEEP_LAST,
                depth: int = DEFAULT_DEPTH, explicit_durability: bool = False) -> str:
    """The QoS field of a token (rmw_zenoh's ``qos_to_keyexpr``): ``R:D:H,depth:deadline:lifespan:liveliness``
    with every value equal to rmw_zenoh's default left empty (reliable, volatile, keep-last, depth 42, infinite
    deadline/lifespan/lease, automatic liveliness: the last three are always the defaults here).
    ``qos_keyexpr(depth=10)`` is ``::,10:,:,:,,`` (a ``QoS(10)`` publisher). ``explicit_durability`` writes the
    durability even when it is volatile (``:2:…``): the oldest releases (Humble 0.1.0-0.1.1, Jazzy 0.2.0-0.2.2,
    Rolling 0.3.0-0.4.0) default to transient-local, so an empty field means something else there, while an
    explicit ``2`` reads as volatile in every release."""
    def field(v, default):
        return "" if v == default else str(v)

    dur = str(durability) if explicit_durability else field(durability, VOLATILE)
    return (f"{field(reliability, RELIABLE)}:{dur}:{field(history, KEEP_LAST)},"
            f"{field(depth, DEFAULT_DEPTH)}:,:,:,,")


def _check_name(what: str, name: str) -> None:
    if not _ROS_NAME.fullmatch(name):
        raise ValueError(f"{what} {name!r} is not a valid ROS 2 name (letters, digits, '_', not starting with a digit)")


def _check_namespace(ns: str) -> None:
    if ns != "/" and not (ns.startswith("/") and all(_ROS_NAME.fullmatch(p) for p in ns[1:].split("/"))):
        raise ValueError(f"ROS 2 namespace {ns!r} must be '/' or '/a/b' with valid names")


def node_token(domain: int, zid: str, node_id: int, name: str, namespace: str = "/", enclave: str = "/") -> str:
    """The liveliness key expression of a node (``NN``): the node id stands for the entity id too."""
    return "/".join([LIVELINESS, str(domain), zid, str(node_id), str(node_id), NODE, mangle(enclave),
                     mangle(namespace), mangle(name)])


def entity_token(domain: int, zid: str, node_id: int, entity_id: int, kind: str, node: str, topic: str,
                 dds_type: str, type_hash: str, qos: str, namespace: str = "/", enclave: str = "/") -> str:
    """The liveliness key expression of a publisher (``MP``), subscription (``MS``), service (``SS``) or client
    (``SC``) of node ``node``: ``topic`` is the fully qualified name, ``dds_type`` the DDS type name
    (:func:`dds_type_name`), ``type_hash`` as the robot announces it (``RIHS01_…``; ``TypeHashNotSupported`` on
    Humble), ``qos`` from :func:`qos_keyexpr`."""
    if kind not in _ENTITY_KINDS[1:]:
        raise ValueError(f"entity kind {kind!r} is not one of {_ENTITY_KINDS[1:]}")
    parts = [LIVELINESS, str(domain), zid, str(node_id), str(entity_id), kind, mangle(enclave), mangle(namespace),
             mangle(node), mangle(topic), mangle(dds_type), mangle(type_hash), qos]
    if any(not p for p in parts):
        raise ValueError(f"a liveliness token cannot have an empty part: {parts}")
    return "/".join(parts)


# --- the GID: XXH3-128 of the entity's liveliness key expression --------------------------------------------
_M64 = (1 << 64) - 1
_P32_1, _P32_2, _P32_3 = 0x9E3779B1, 0x85EBCA77, 0xC2B2AE3D
_P64_1, _P64_2, _P64_3, _P64_4, _P64_5 = (0x9E3779B185EBCA87, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9,
                                          0x85EBCA77C2B2AE63, 0x27D4EB2F165667C5)
_MX1, _MX2 = 0x165667919E3779F9, 0x9FB21C651E98DF25
_SECRET = bytes.fromhex(  # XXH3's default 192-byte secret (kSecret)
    "b8fe6c3923a44bbe7c01812cf721ad1cded46de9839097db7240a4a4b7b3671fcb79e64eccc0e578825ad07dccff7221"
    "b8084674f743248ee03590e6813a264c3c2852bb91c300cb88d0658b1b532ea371644897a20df94e3819ef46a9deacd8"
    "a8fa763fe39c343ff9dcbbc7c70b4f1d8a51e04bcdb45931c89f7ec9d9787364eac5ac8334d3ebc3c581a0fffa1363eb"
    "170ddd51b7f0da49d316552629d4689e2b16be587d47a1fc8ff8b8d17ad031ce45cb3a8f95160428afd7fbcabb4b407e")


def _r64(b: bytes, i: int) -> int:
    return int.from_bytes(b[i:i + 8], "little")


def _r32(b: bytes, i: int) -> int:
    return int.from_bytes(b[i:i + 4], "little")


def _avalanche(h: int) -> int:
    h ^= h >> 37
    h = (h * _MX1) & _M64
    return h ^ (h >> 32)


def _xxh64_avalanche(h: int) -> int:
    h ^= h >> 33
    h = (h * _P64_2) & _M64
    h ^= h >> 29
    h = (h * _P64_3) & _M64
    return h ^ (h >> 32)


def _fold64(a: int, b: int) -> int:
    p = (a & _M64) * (b & _M64)
    return (p & _M64) ^ (p >> 64)


def _mix16(d: bytes, i: int, s: int) -> int:
    return _fold64(_r64(d, i) ^ _r64(_SECRET, s), _r64(d, i + 8) ^ _r64(_SECRET, s + 8))


def _mix32(lo: int, hi: int, d: bytes, i1: int, i2: int, s: int) -> tuple[int, int]:
    lo = (lo + _mix16(d, i1, s)) & _M64
    lo ^= (_r64(d, i2) + _r64(d, i2 + 8)) & _M64
    hi = (hi + _mix16(d, i2, s + 16)) & _M64
    hi ^= (_r64(d, i1) + _r64(d, i1 + 8)) & _M64
    return lo, hi


def _finish(lo: int, hi: int, n: int) -> tuple[int, int]:
    low = _avalanche((lo + hi) & _M64)
    high = (-_avalanche((lo * _P64_1 + hi * _P64_4 + n * _P64_2) & _M64)) & _M64
    return low, high


def xxh3_128(data: bytes) -> tuple[int, int]:
    """XXH3-128 of ``data`` (seed 0, default secret) as ``(low64, high64)``: what rmw_zenoh's
    ``simplified_XXH3_128bits`` computes (checked against xxHash's own test vectors, tests/test_ros2_vectors.py)."""
    d, n = bytes(data), len(data)
    if n == 0:
        return (_xxh64_avalanche(_r64(_SECRET, 64) ^ _r64(_SECRET, 72)),
                _xxh64_avalanche(_r64(_SECRET, 80) ^ _r64(_SECRET, 88)))
    if n <= 3:
        c1, c2, c3 = d[0], d[n >> 1], d[n - 1]
        combl = (c1 << 16) | (c2 << 24) | c3 | (n << 8)
        sw = int.from_bytes(combl.to_bytes(4, "little"), "big")
        combh = ((sw << 13) | (sw >> 19)) & 0xFFFFFFFF
        return (_xxh64_avalanche(combl ^ (_r32(_SECRET, 0) ^ _r32(_SECRET, 4))),
                _xxh64_avalanche(combh ^ (_r32(_SECRET, 8) ^ _r32(_SECRET, 12))))
    if n <= 8:
        keyed = (_r32(d, 0) + (_r32(d, n - 4) << 32)) ^ (_r64(_SECRET, 16) ^ _r64(_SECRET, 24))
        p = keyed * ((_P64_1 + (n << 2)) & _M64)
        lo, hi = p & _M64, p >> 64
        hi = (hi + (lo << 1)) & _M64
        lo ^= hi >> 3
        lo ^= lo >> 35
        lo = (lo * _MX2) & _M64
        lo ^= lo >> 28
        return lo, _avalanche(hi)
    if n <= 16:
        in_lo, in_hi = _r64(d, 0), _r64(d, n - 8)
        p = (in_lo ^ in_hi ^ (_r64(_SECRET, 32) ^ _r64(_SECRET, 40))) * _P64_1
        lo, hi = p & _M64, p >> 64
        lo = (lo + ((n - 1) << 54)) & _M64
        in_hi ^= _r64(_SECRET, 48) ^ _r64(_SECRET, 56)
        hi = (hi + in_hi + (in_hi & 0xFFFFFFFF) * (_P32_2 - 1)) & _M64
        lo ^= int.from_bytes(hi.to_bytes(8, "little"), "big")
        p = lo * _P64_2
        h_lo, h_hi = p & _M64, ((p >> 64) + hi * _P64_2) & _M64
        return _avalanche(h_lo), _avalanche(h_hi)
    if n <= 128:
        lo, hi = (n * _P64_1) & _M64, 0
        if n > 32:
            if n > 64:
                if n > 96:
                    lo, hi = _mix32(lo, hi, d, 48, n - 64, 96)
                lo, hi = _mix32(lo, hi, d, 32, n - 48, 64)
            lo, hi = _mix32(lo, hi, d, 16, n - 32, 32)
        lo, hi = _mix32(lo, hi, d, 0, n - 16, 0)
        return _finish(lo, hi, n)
    if n <= 240:
        lo, hi = (n * _P64_1) & _M64, 0
        for i in range(32, 160, 32):
            lo, hi = _mix32(lo, hi, d, i - 32, i - 16, i - 32)
        lo, hi = _avalanche(lo), _avalanche(hi)
        for i in range(160, n + 1, 32):
            lo, hi = _mix32(lo, hi, d, i - 32, i - 16, 3 + i - 160)
        lo, hi = _mix32(lo, hi, d, n - 16, n - 32, 136 - 17 - 16)
        return _finish(lo, hi, n)
    return _xxh3_long(d, n)


def _xxh3_long(d: bytes, n: int) -> tuple[int, int]:
    acc = [_P32_3, _P64_1, _P64_2, _P64_3, _P64_4, _P32_2, _P64_5, _P32_1]

    def stripe(i: int, s: int) -> None:
        for lane in range(8):
            v = _r64(d, i + 8 * lane)
            k = v ^ _r64(_SECRET, s + 8 * lane)
            acc[lane ^ 1] = (acc[lane ^ 1] + v) & _M64
            acc[lane] = (acc[lane] + (k & 0xFFFFFFFF) * (k >> 32)) & _M64

    per_block = (len(_SECRET) - 64) // 8  # 16 stripes of 64 bytes
    block = 64 * per_block
    blocks = (n - 1) // block
    for b in range(blocks):
        for k in range(per_block):
            stripe(b * block + 64 * k, 8 * k)
        for lane in range(8):  # scramble
            a = acc[lane]
            a ^= a >> 47
            a ^= _r64(_SECRET, len(_SECRET) - 64 + 8 * lane)
            acc[lane] = (a * _P32_1) & _M64
    for k in range(((n - 1) - block * blocks) // 64):
        stripe(blocks * block + 64 * k, 8 * k)
    stripe(n - 64, len(_SECRET) - 64 - 7)

    def merge(s: int, start: int) -> int:
        r = start
        for i in range(4):
            lo, hi = acc[2 * i] ^ _r64(_SECRET, s + 16 * i), acc[2 * i + 1] ^ _r64(_SECRET, s + 16 * i + 8)
            r = (r + _fold64(lo, hi)) & _M64
        return _avalanche(r)

    return merge(11, (n * _P64_1) & _M64), merge(len(_SECRET) - 64 - 11, ~(n * _P64_2) & _M64)


def entity_gid(token: str) -> bytes:
    """The 16-byte GID rmw_zenoh gives the entity whose liveliness key expression is ``token``: XXH3-128 of
    the key expression, low 64 bits then high 64 bits, little-endian (liveliness_utils.cpp ``Entity``)."""
    lo, hi = xxh3_128(token.encode())
    return struct.pack("<QQ", lo, hi)


# --- attachments --------------------------------------------------------------------------------------------
def attachment(seq: int, gid: bytes, timestamp_ns: int | None = None, *, legacy: bool = False) -> bytes:
    """rmw_zenoh's publication attachment. Current format (33 bytes): int64 sequence number, int64 source
    timestamp (ns since the epoch), both little-endian, then the GID as zenoh-serialized bytes (length 16 as one
    LEB128 byte, then the 16 bytes). ``legacy``: the labelled format of Jazzy 0.2.0–0.2.3 (77 bytes): each value
    preceded by its name as a zenoh-serialized string."""
    gid = bytes(gid)
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID has {GID_SIZE} bytes, got {len(gid)}")
    ts = time.time_ns() if timestamp_ns is None else int(timestamp_ns)
    values = (struct.pack("<q", seq), struct.pack("<q", ts), bytes([GID_SIZE]) + gid)
    if not legacy:
        return b"".join(values)
    return b"".join(bytes([len(k)]) + k.encode() + v for k, v in zip(LEGACY_LABELS, values))


def read_attachment(data: bytes, *, legacy: bool = False) -> tuple[int, int, bytes]:
    """``(sequence number, source timestamp, GID)`` of an attachment in the current (or ``legacy``) format;
    ValueError for anything else (wrong length, wrong GID length, labels, trailing bytes)."""
    data = bytes(data)
    if not legacy:
        if len(data) != ATTACHMENT_SIZE or data[16] != GID_SIZE:
            raise ValueError(f"not an rmw_zenoh attachment ({len(data)} bytes, need {ATTACHMENT_SIZE} with a "
                             f"16-byte GID)")
        seq, ts = struct.unpack_from("<qq", data)
        return seq, ts, data[17:]
    out, i = [], 0
    for label, size in zip(LEGACY_LABELS, (8, 8, 1 + GID_SIZE)):
        n = len(label)
        if data[i:i + 1 + n] != bytes([n]) + label.encode():
            raise ValueError(f"not a legacy rmw_zenoh attachment: no {label!r} label at byte {i}")
        i += 1 + n
        out.append(data[i:i + size])
        i += size
    if i != len(data) or len(out[2]) != 1 + GID_SIZE or out[2][0] != GID_SIZE:
        raise ValueError(f"not a legacy rmw_zenoh attachment ({len(data)} bytes, need {LEGACY_ATTACHMENT_SIZE})")
    return struct.unpack("<q", out[0])[0], struct.unpack("<q", out[1])[0], out[2][1:]


def attachment_format(data: bytes | None) -> str:
    """``current``, ``legacy``, ``none`` (no attachment) or ``unknown``: which rmw_zenoh format ``data`` is in."""
    if data is None:
        return "none"
    for name, legacy in (("current", False), ("legacy", True)):
        try:
            read_attachment(data, legacy=legacy)
            return name
        except ValueError:
            pass
    return "unknown"


# --- the graph ------------------------------------------------------------------------------------------
def find_topic(session, domain: int, topic: str, kind: str, timeout: float = 3.0, *, dds_type: str | None = None,
               exclude_zid: str | None = None) -> tuple[str, str]:
    """``(data key, type hash)`` of ``topic`` from the graph: the first ``kind`` (``MS`` subscription,
    ``MP`` publication) entity token for it (not from session ``exclude_zid``). Raises LookupError if none
    answers in ``timeout`` s, or if the topic has another type than ``dds_type``."""
    want = topic.strip("/")
    other = None
    for r in session.liveliness().get(f"{LIVELINESS}/{domain}/**", timeout=timeout):
        if r.ok is None:
            continue
        parts = str(r.ok.key_expr).split("/")
        if (len(parts) < 13 or parts[5] != kind or parts[2] == exclude_zid
                or demangle(parts[9]).strip("/") != want):
            continue
        dds, h = demangle(parts[10]), demangle(parts[11])
        if dds_type is not None and dds != dds_type:
            other = dds
            continue
        return f"{domain}/{want}/{dds}/{h}", h
    if other is not None:
        raise LookupError(f"topic /{want} on ROS 2 domain {domain} has type {other}, not {dds_type}")
    raise LookupError(f"no {kind} entity for topic /{want} on ROS 2 domain {domain} (is the robot up, on this router?)")


def trajectory(joints, q, qd=None, qdd=None, times=None) -> bytes:
    """CDR bytes of a ``JointTrajectory``: ``q (n,D)`` positions at ``times (n,)`` s after it starts."""
    m = _messages()
    q = np.atleast_2d(np.asarray(q, float))
    pts = []
    for t in range(q.shape[0]):
        s = float(times[t])
        sec = int(s)
        ns = int(round((s - sec) * 1e9))
        if ns >= 1_000_000_000:
            sec, ns = sec + 1, ns - 1_000_000_000
        pts.append(m["JointTrajectoryPoint"](
            [float(x) for x in q[t]], [] if qd is None else [float(x) for x in qd[t]],
            [] if qdd is None else [float(x) for x in qdd[t]], [], m["Duration"](sec, ns)))
    return m["JointTrajectory"](m["Header"](m["Time"](0, 0), ""), list(joints), pts).serialize()


STRING_TYPE = "std_msgs/msg/String"


def string_message(text: str) -> bytes:
    """CDR bytes of a ``std_msgs/msg/String`` (no pycdr2 needed): encapsulation ``00 01 00 00``, then the
    string as a uint32 length counting its terminating NUL, the UTF-8 bytes and the NUL."""
    b = text.encode() + b"\0"
    return b"\x00\x01\x00\x00" + struct.pack("<I", len(b)) + b


def graph_tokens(session, domain: int, timeout: float = 2.0) -> list[list[str]]:
    """Every liveliness token of ROS 2 domain ``domain``, split into its ``/`` parts."""
    replies = session.liveliness().get(f"{LIVELINESS}/{domain}/**", timeout=timeout)
    return [str(r.ok.key_expr).split("/") for r in replies if r.ok is not None]


def sniff_attachments(session, domain: int, seconds: float = 2.0, exclude_zid: str | None = None,
                      tokens: list[list[str]] | None = None) -> dict[str, set[str]]:
    """Topic → the attachment formats (:func:`attachment_format`) of what the graph's publishers (``MP``
    tokens, not of session ``exclude_zid``) put on it during ``seconds``: which rmw_zenoh the robot runs."""
    keys: dict[str, str] = {}
    for p in graph_tokens(session, domain) if tokens is None else tokens:
        if len(p) >= 13 and p[5] == PUBLISHER and p[2] != exclude_zid:
            name = demangle(p[9])
            keys[f"{domain}/{name.strip('/')}/{demangle(p[10])}/{demangle(p[11])}"] = name
    seen: dict[str, set[str]] = {}
    lock = threading.Lock()

    def on(topic):
        def cb(sample):
            att = sample.attachment
            with lock:
                seen.setdefault(topic, set()).add(attachment_format(None if att is None else att.to_bytes()))
        return cb

    subs = [session.declare_subscriber(k, on(t)) for k, t in keys.items()]
    time.sleep(seconds)
    for sub in subs:
        sub.undeclare()
    with lock:
        return {t: set(v) for t, v in seen.items()}


def hello(argv: list[str] | None = None) -> int:
    """``python -m pi2_dist.robot.ros2``: the first step before driving an arm (docs/robots.md §7). Publishes a
    few ``std_msgs/msg/String`` on a harmless topic, as a node of the robot's ROS graph, for the robot's own
    ``ros2 topic echo`` to print; says which attachment format the robot's publishers use."""
    import argparse

    import zenoh

    from pi2_dist.transport.session import make_config

    env = os.environ
    ap = argparse.ArgumentParser(prog="python -m pi2_dist.robot.ros2", description=(
        "Publish a few std_msgs/msg/String on a harmless topic of a ROS 2 robot on rmw_zenoh. Start "
        "`ros2 topic echo /pi2_hello std_msgs/msg/String` on the robot first: it should print them."))
    ap.add_argument("--connect", default=env.get("PI2_ROS2_CONNECT", Ros2Arm.connect), help="the robot's Zenoh router")
    ap.add_argument("--domain", type=int, default=int(env.get("PI2_ROS2_DOMAIN", Ros2Arm.domain)))
    ap.add_argument("--topic", default="/pi2_hello")
    ap.add_argument("--node", default="pi2_hello")
    ap.add_argument("--count", type=int, default=10)
    ap.add_argument("--period", type=float, default=0.5)
    ap.add_argument("--wait", type=float, default=10.0, help="seconds to wait for the echo's subscription")
    ap.add_argument("--legacy", action="store_true", default=None,
                    help="send the legacy attachment (rmw_zenoh Jazzy 0.2.0-0.2.3); "
                         "default: PI2_ROS2_LEGACY_ATTACHMENT")
    a = ap.parse_args(argv)
    legacy = _env_flag("PI2_ROS2_LEGACY_ATTACHMENT", False) if a.legacy is None else True
    mine = "legacy" if legacy else "current"
    topic = "/" + a.topic.strip("/")
    _check_name("node name", a.node)
    s = zenoh.open(make_config("client", connect=[a.connect]))
    try:
        zid = str(s.info.zid())
        toks = graph_tokens(s, a.domain)
        nodes = sorted({demangle(p[7]).rstrip("/") + "/" + p[8] for p in toks if len(p) == 9 and p[5] == NODE})
        print(f"ROS 2 domain {a.domain} at {a.connect}: {len(nodes)} node(s){': ' if nodes else ''}"
              f"{', '.join(nodes[:12])}{' ...' if len(nodes) > 12 else ''}")
        seen = sniff_attachments(s, a.domain, 2.0, zid, toks)
        for t, f in sorted(seen.items()):
            print(f"  {t}: {', '.join(sorted(f))} attachment")
        robot = {f for fs in seen.values() for f in fs} & set(RELEASES)
        if len(robot) == 1:
            (fmt,) = robot
            print(f"the robot's rmw_zenoh uses the {fmt} attachment format ({RELEASES[fmt]})")
            if fmt != mine:
                fix = "set PI2_ROS2_LEGACY_ATTACHMENT=1 (or --legacy)" if fmt == "legacy" else \
                    "unset PI2_ROS2_LEGACY_ATTACHMENT (and no --legacy)"
                print(f"WARNING: this sends the {mine} format, which that rmw_zenoh cannot read: {fix}; "
                      "sending anyway (a test topic)")
        else:
            print("cannot tell the robot's attachment format from its publishers "
                  f"({'none seen' if not robot else 'both seen'}); sending the {mine} format ({RELEASES[mine]})")
        deadline = time.monotonic() + a.wait
        while True:
            try:
                key, h = find_topic(s, a.domain, topic, SUBSCRIPTION, 1.0, dds_type=dds_type_name(STRING_TYPE),
                                    exclude_zid=zid)
                break
            except LookupError as e:
                if time.monotonic() > deadline:
                    print(f"{e}: start `ros2 topic echo {topic} std_msgs/msg/String` on the robot first")
                    return 1
        node_tok = node_token(a.domain, zid, 0, a.node)
        pub_tok = entity_token(a.domain, zid, 0, 1, PUBLISHER, a.node, topic, dds_type_name(STRING_TYPE), h,
                               qos_keyexpr(depth=10, explicit_durability=True))
        gid = entity_gid(pub_tok)
        decl = [s.liveliness().declare_token(node_tok)]
        pub = s.declare_publisher(key)
        decl += [pub, s.liveliness().declare_token(pub_tok)]
        print(f"node /{a.node} publishing on {topic} (key {key}, GID {gid.hex()}, {mine} attachment)")
        time.sleep(0.5)  # let the robot's graph see the publisher
        for i in range(1, a.count + 1):
            pub.put(string_message(f"pi2 hello {i}"), attachment=attachment(i, gid, legacy=legacy))
            time.sleep(a.period)
        print(f"sent {a.count}: the robot's `ros2 topic echo {topic}` should have printed data: 'pi2 hello 1' to "
              f"'pi2 hello {a.count}' (nothing, or the echo dying with an exception: a format mismatch, "
              "docs/robots.md section 7)")
        for d in reversed(decl):
            d.undeclare()
        return 0
    finally:
        s.close()


def _env_flag(name: str, default: bool) -> bool:
    v = os.environ.get(name)
    if v is None or v.strip() == "":
        return default
    if v.strip().lower() in ("1", "true", "yes", "on"):
        return True
    if v.strip().lower() in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"{name}={v!r}: use 1 or 0")


#: the rmw_zenoh releases that read (and send) each attachment format (docs/robots.md §7)
RELEASES = {"current": "Jazzy >= 0.2.4, Kilted, Rolling >= 0.6.0, Humble >= 0.1.2",
            "legacy": "Jazzy 0.2.0-0.2.3, Rolling 0.3.0-0.5.0, Humble 0.1.0-0.1.1"}


class Ros2Arm(RobotDriver):
    """A ROS 2 arm behind a ``joint_trajectory_controller`` on rmw_zenoh (module docstring).

    Settings (class attributes, or the environment): ``connect`` (``PI2_ROS2_CONNECT``, the robot's
    Zenoh router, default :data:`~pi2_dist.protocol.keys.DEFAULT_ENDPOINT`), ``domain`` (``PI2_ROS2_DOMAIN``, 0), ``joints``
    (``PI2_ROS2_JOINTS``, comma-separated; default: as the joint states name them), ``command_topic``
    (``PI2_ROS2_COMMAND``, ``/joint_trajectory_controller/joint_trajectory``), ``state_topic``
    (``PI2_ROS2_STATES``, ``/joint_states``), ``node_name`` / ``node_namespace`` (``PI2_ROS2_NODE``,
    ``PI2_ROS2_NAMESPACE``: the driver's node in the ROS graph, ``/pi2_robot_worker``), ``legacy_attachment``
    (``PI2_ROS2_LEGACY_ATTACHMENT=1``, or ``Ros2Arm(legacy_attachment=True)``: send the labelled attachment of
    rmw_zenoh Jazzy 0.2.0–0.2.3 instead of the current one). Subclasses must give :meth:`limits`.
    """

    connect = DEFAULT_ENDPOINT
    domain = 0
    joints: tuple[str, ...] = ()
    command_topic = "/joint_trajectory_controller/joint_trajectory"
    state_topic = "/joint_states"
    node_name = "pi2_robot_worker"
    node_namespace = "/"
    legacy_attachment = False
    #: QoS announced in the tokens: the command publisher blocks rather than drops (reliable, keep-all, which
    #: is what rmw_zenoh maps to Zenoh's BLOCK congestion control); the state subscription is rmw_zenoh's default
    #: (reliable, keep-last 42); both volatile, written out so that every rmw_zenoh release reads it so
    command_qos = qos_keyexpr(history=KEEP_ALL, explicit_durability=True)
    state_qos = qos_keyexpr(explicit_durability=True)
    home_time = 2.0
    settle = (2e-3, 2e-2)  # |q − home| and |q̇| under which the arm counts as home and at rest

    def __init__(self, *, legacy_attachment: bool | None = None) -> None:
        env = os.environ
        self.connect = env.get("PI2_ROS2_CONNECT", self.connect)
        self.domain = int(env.get("PI2_ROS2_DOMAIN", self.domain))
        self.joints = tuple(j for j in env.get("PI2_ROS2_JOINTS", ",".join(self.joints)).split(",") if j)
        self.command_topic = "/" + env.get("PI2_ROS2_COMMAND", self.command_topic).strip("/")
        self.state_topic = "/" + env.get("PI2_ROS2_STATES", self.state_topic).strip("/")
        self.node_name = env.get("PI2_ROS2_NODE", self.node_name)
        self.node_namespace = env.get("PI2_ROS2_NAMESPACE", self.node_namespace)
        self.legacy_attachment = (_env_flag("PI2_ROS2_LEGACY_ATTACHMENT", bool(self.legacy_attachment))
                                  if legacy_attachment is None else bool(legacy_attachment))
        _check_name("ROS 2 node name", self.node_name)
        _check_namespace(self.node_namespace)
        self.session = None
        self.task = None  # the task of the last prepare: its forward kinematics give ee
        self._states: list[tuple[float, np.ndarray, np.ndarray]] = []  # (arrival, position, velocity)
        self._lock = threading.Lock()
        self._seq = 0
        self._decl: list = []  # what prepare declared, undeclared in reverse by close
        self.tokens: dict[str, str] = {}  # NN / MP / MS → the key expressions this driver declared
        self.gid = b""
        self.robot_attachment = ""  # the format of the robot's own joint-state attachments (attachment_format)

    @property
    def attachment_format(self) -> str:
        return "legacy" if self.legacy_attachment else "current"

    # --- connection -----------------------------------------------------------------------------
    def prepare(self, task) -> None:
        from .runner import initial_reference

        if initial_reference(task).get("gains"):
            raise ValueError(f"task {task.name} sends a gain schedule; a JointTrajectory controller takes joint "
                             "targets only (write a driver that applies ref.gains)")
        self.task = task
        if self.session is not None:
            return
        try:
            self._join()
        except BaseException:
            self.close()
            raise

    def _join(self) -> None:
        import zenoh

        from pi2_dist.transport.session import make_config

        self.session = zenoh.open(make_config("client", connect=[self.connect]))
        zid = str(self.session.info.zid())
        cmd_key, cmd_hash = find_topic(self.session, self.domain, self.command_topic, SUBSCRIPTION,
                                       dds_type=dds_type_name(TRAJECTORY_TYPE), exclude_zid=zid)
        state_key, state_hash = find_topic(self.session, self.domain, self.state_topic, PUBLISHER,
                                           dds_type=dds_type_name(JOINT_STATE_TYPE), exclude_zid=zid)
        self.command_key = cmd_key
        lv = self.session.liveliness()
        ns, node = self.node_namespace, self.node_name
        # entity ids as one rmw_zenoh context gives them: the node 0, then its publisher 1 and subscription 2
        self.tokens = {
            NODE: node_token(self.domain, zid, 0, node, ns),
            PUBLISHER: entity_token(self.domain, zid, 0, 1, PUBLISHER, node, self.command_topic,
                                    dds_type_name(TRAJECTORY_TYPE), cmd_hash, self.command_qos, ns),
            SUBSCRIPTION: entity_token(self.domain, zid, 0, 2, SUBSCRIPTION, node, self.state_topic,
                                       dds_type_name(JOINT_STATE_TYPE), state_hash, self.state_qos, ns),
        }
        self.gid = entity_gid(self.tokens[PUBLISHER])
        self._decl.append(lv.declare_token(self.tokens[NODE]))
        self._pub = self.session.declare_publisher(cmd_key, congestion_control=zenoh.CongestionControl.BLOCK)
        self._decl.append(self._pub)
        self._decl.append(lv.declare_token(self.tokens[PUBLISHER]))
        self._seq = 0  # the first publication is number 1, as rmw_zenoh's
        self._decl.append(self.session.declare_subscriber(state_key, self._on_state))
        self._decl.append(lv.declare_token(self.tokens[SUBSCRIPTION]))
        self._wait_state(3.0)
        self._check_robot_attachments()
        log.info("ROS 2: node %s%s joined domain %d (publisher GID %s), sending the %s attachment format",
                 ns.rstrip("/") + "/", node, self.domain, self.gid.hex(), self.attachment_format)

    def _check_robot_attachments(self) -> None:
        """The robot's joint-state publisher runs the robot's rmw_zenoh: its attachments tell which format the
        robot's subscriptions (the controller's) read. Refuse a definite mismatch before anything moves."""
        seen, mine = self.robot_attachment, self.attachment_format
        if seen == mine:
            return
        if seen in RELEASES:
            fix = "set PI2_ROS2_LEGACY_ATTACHMENT=1" if seen == "legacy" else "unset PI2_ROS2_LEGACY_ATTACHMENT"
            raise RuntimeError(f"the robot's rmw_zenoh uses the {seen} attachment format ({RELEASES[seen]}) and "
                               f"cannot read this driver's {mine} one: {fix} (docs/robots.md section 7)")
        log.warning("ROS 2: the messages on %s carry %s attachment: cannot tell which rmw_zenoh the robot runs; "
                    "sending the %s format (%s)", self.state_topic, "no" if seen == "none" else "an unknown", mine,
                    RELEASES[mine])

    def _on_state(self, sample) -> None:
        try:
            m = msg("JointState").deserialize(sample.payload.to_bytes())
        except Exception:
            return  # not a JointState: ignore
        att = sample.attachment
        self.robot_attachment = attachment_format(None if att is None else att.to_bytes())
        names = list(m.name)
        order = [names.index(j) for j in self.joints] if self.joints and set(self.joints) <= set(names) \
            else list(range(len(names)))
        pos = np.array([m.position[i] for i in order], float)
        vel = np.array([m.velocity[i] for i in order], float) if len(m.velocity) == len(names) else np.zeros(len(order))
        if not self.joints:
            self.joints = tuple(names)
        with self._lock:
            self._states.append((time.monotonic(), pos, vel))
            if len(self._states) > 100_000:
                del self._states[:50_000]

    def _wait_state(self, timeout: float):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            with self._lock:
                if self._states:
                    return self._states[-1]
            time.sleep(0.01)
        raise RuntimeError(f"no joint states on {self.state_topic} within {timeout} s")

    def _send(self, payload: bytes) -> None:
        self._seq += 1
        self._pub.put(payload, attachment=attachment(self._seq, self.gid, legacy=self.legacy_attachment))

    # --- moving ---------------------------------------------------------------------------------
    def go_home(self, home: np.ndarray, should_stop: Callable[[], bool]) -> None:
        _, q0, _ = self._wait_state(1.0)
        self._send(trajectory(self.joints, [home], times=[self.home_time]))
        t0 = time.monotonic()
        q = q0
        while time.monotonic() - t0 < self.home_time + 3.0:
            _, q, qd = self._wait_state(1.0)
            if np.max(np.abs(q - home)) < self.settle[0] and np.max(np.abs(qd)) < self.settle[1]:
                return
            time.sleep(0.01)
        if np.max(np.abs(q - q0)) < self.settle[0] and np.max(np.abs(q0 - home)) >= self.settle[0]:
            raise RuntimeError(f"the arm did not move at all in {self.home_time + 3.0:.1f} s: the controller ignored "
                               f"the command on {self.command_topic} (is it active? does its rmw_zenoh read the "
                               f"{self.attachment_format} attachment format ({RELEASES[self.attachment_format]})? "
                               "docs/robots.md section 7)")
        raise RuntimeError(f"the arm did not settle at home within {self.home_time + 3.0:.1f} s (at {np.round(q, 4)})")

    def execute(self, ref: Reference, should_stop: Callable[[], bool]) -> Signals:
        N = ref.n_steps
        times = (np.arange(N) + 1) * ref.dt
        with self._lock:
            self._states.clear()
        t0 = time.monotonic()
        self._send(trajectory(self.joints, ref.q, ref.qd, ref.qdd, times))
        while time.monotonic() - t0 < ref.duration + 0.05:  # a little past the end: the last sample
            if should_stop():
                raise Aborted(f"stopped {time.monotonic() - t0:.2f} s into the movement")
            time.sleep(0.005)
        with self._lock:
            st = list(self._states)
        if len(st) < 2:
            raise RuntimeError("no joint states recorded during the movement")
        ts = np.array([s[0] - t0 for s in st])
        P, V = np.stack([s[1] for s in st]), np.stack([s[2] for s in st])
        qpos = np.stack([np.interp(times, ts, P[:, j]) for j in range(P.shape[1])], axis=1)
        qvel = np.stack([np.interp(times, ts, V[:, j]) for j in range(V.shape[1])], axis=1)
        qacc = (qvel - np.vstack([np.zeros((1, qvel.shape[1])), qvel[:-1]])) / ref.dt
        signals = {"qpos": qpos, "qvel": qvel, "qacc": qacc}
        ee = self.end_effector(qpos)
        if ee is not None:
            signals["ee"] = np.asarray(ee, float)
        return signals

    def end_effector(self, qpos: np.ndarray) -> np.ndarray | None:
        """``ee (N, ...)`` from the measured joint angles ``qpos (N,D)``, or None (no ``ee`` is recorded);
        default: the task's :meth:`~pi2_dist.core.task.Task.forward_kinematics` (for the via-point tasks
        the planar arm of equal links summing to 1 m). Override for your robot's kinematics."""
        return None if self.task is None else self.task.forward_kinematics(qpos)

    def stop(self) -> None:
        if self.session is not None:
            with self._lock:
                q = self._states[-1][1] if self._states else None
            if q is not None:
                self._send(trajectory(self.joints, [q], times=[0.05]))

    def close(self) -> None:
        """Withdraw the driver's tokens (the node leaves the ROS graph), its publisher and subscription, and
        close the session."""
        while self._decl:
            d = self._decl.pop()
            try:
                d.undeclare()
            except Exception:
                log.debug("undeclaring %r failed", d, exc_info=True)
        if self.session is not None:
            try:
                self.session.close()
            finally:
                self.session = None


if __name__ == "__main__":
    raise SystemExit(hello())
