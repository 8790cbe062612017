"""How rmw_zenoh reads what a publisher sends it, written from rmw_zenoh's sources (not from
pi2_dist.robot.ros2, whose output it judges): the stand-in arm (:mod:`support.ros2_standin`) decodes with it,
and tests/test_ros2_vectors.py checks it on the same vectors as the driver.

- :func:`decode_attachment`: ``AttachmentData(const zenoh::Bytes &)`` of rmw_zenoh_cpp/src/detail/
  attachment_helpers.cpp — current (Jazzy >= 0.2.4, Kilted, Rolling >= 0.6.0, Humble >= 0.1.2): a
  ``zenoh::ext::Deserializer`` reads ``int64_t``, ``int64_t``, ``std::array<uint8_t, 16>`` (zenoh-cpp's
  serialization.hxx: a sequence length, LEB128, that must equal 16, then 16 ``uint8_t``); legacy (Jazzy
  0.2.0–0.2.3, Rolling 0.3.0–0.5.0, Humble 0.1.0–0.1.1): a ``std::string`` label before each value, compared with
  ``sequence_number`` / ``source_timestamp`` / ``source_gid``. Where upstream throws, this raises
  :class:`Rejected`. One deliberate difference: upstream ignores bytes left after the GID (it never calls
  ``is_done()``); this rejects them, so a stand-in is stricter than a robot, never more lenient.
- :func:`parse_entity`: ``Entity::make(const std::string & keyexpr)`` of liveliness_utils.cpp (parts, admin
  space, entity kind, demangling) with ``keyexpr_to_qos``; :func:`topic_keyexpr`: ``TopicInfo``'s data key.
- :func:`gid_of`: the ``Entity`` constructor's GID, XXH3-128 of the liveliness key expression (low64 then high64
  copied in host order: little-endian). It uses the reference C xxHash (libxxhash) when the machine has it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import struct
from dataclasses import dataclass, field

GID_SIZE = 16


class Rejected(ValueError):
    """rmw_zenoh would throw (or, for trailing bytes, this stand-in refuses) on this input."""


class _Reader:
    """zenoh-ext's deserializer: little-endian fixed-size integers, LEB128 lengths, length-prefixed strings."""

    def __init__(self, data: bytes) -> None:
        self.b, self.i = bytes(data), 0

    def take(self, n: int) -> bytes:
        if self.i + n > len(self.b):
            raise Rejected(f"Deserialization failure: {n} bytes wanted at byte {self.i}, {len(self.b) - self.i} left")
        out = self.b[self.i:self.i + n]
        self.i += n
        return out

    def int64(self) -> int:
        return struct.unpack("<q", self.take(8))[0]

    def length(self) -> int:
        n, shift = 0, 0
        while True:
            byte = self.take(1)[0]
            n |= (byte & 0x7F) << shift
            if byte < 0x80:
                return n
            shift += 7
            if shift > 63:
                raise Rejected("Deserialization failure: sequence length overflows")

    def string(self) -> str:
        raw = self.take(self.length())
        try:
            return raw.decode()
        except UnicodeDecodeError:
            raise Rejected("Deserialization failure: string is not UTF-8") from None

    def gid(self) -> bytes:
        n = self.length()
        if n != GID_SIZE:
            raise Rejected(f"Incorrect sequence size: {n} (std::array<uint8_t, {GID_SIZE}>)")
        return self.take(GID_SIZE)

    def done(self) -> None:
        if self.i != len(self.b):
            raise Rejected(f"{len(self.b) - self.i} bytes after the GID (rmw_zenoh would ignore them; the stand-in "
                           "does not)")


@dataclass(frozen=True)
class Attachment:
    sequence_number: int
    source_timestamp: int
    source_gid: bytes


def decode_attachment(data: bytes | None, *, legacy: bool = False) -> Attachment:
    """The attachment as rmw_zenoh's subscription reads it (module docstring); :class:`Rejected` otherwise.
    ``None`` (no attachment): upstream logs "Unable to obtain attachment" and drops the message."""
    if data is None:
        raise Rejected("Unable to obtain attachment")
    r = _Reader(data)
    if legacy:
        values = []
        for label, read in (("sequence_number", r.int64), ("source_timestamp", r.int64), ("source_gid", r.gid)):
            if r.string() != label:
                raise Rejected(f"{label} is not found in the attachment.")
            values.append(read())
        r.done()
        return Attachment(*values)
    seq, ts, gid = r.int64(), r.int64(), r.gid()
    r.done()
    return Attachment(seq, ts, gid)


def encode_attachment(seq: int, ts: int, gid: bytes, *, legacy: bool = False) -> bytes:
    """What rmw_zenoh's ``AttachmentData::serialize_to_zbytes`` puts on the wire (zenoh-ext serializer)."""
    vals = [struct.pack("<q", seq), struct.pack("<q", ts), bytes([GID_SIZE]) + bytes(gid)]
    if not legacy:
        return b"".join(vals)
    labels = ("sequence_number", "source_timestamp", "source_gid")
    return b"".join(bytes([len(k)]) + k.encode() + v for k, v in zip(labels, vals))


# --- liveliness tokens -----------------------------------------------------------------------------------
KINDS = ("NN", "MP", "MS", "SS", "SC")
_HISTORY = {"0": "system_default", "1": "keep_last", "2": "keep_all", "3": "unknown"}
_RELIABILITY = {"0": "system_default", "1": "reliable", "2": "best_effort", "3": "unknown", "4": "best_available"}
_DURABILITY = {"0": "system_default", "1": "transient_local", "2": "volatile", "3": "unknown", "4": "best_available"}
_LIVELINESS = {"0": "system_default", "1": "automatic", "3": "manual_by_topic", "4": "unknown", "5": "best_available"}
DEFAULT_QOS = {"reliability": "reliable", "durability": "volatile", "history": "keep_last", "depth": 42,
               "liveliness": "automatic"}  # qos.cpp


def keyexpr_to_qos(s: str) -> dict:
    """liveliness_utils.cpp ``keyexpr_to_qos``: 6 ``:``-parts; history 2, deadline 2, lifespan 2 and
    liveliness 3 ``,``-parts; empty means rmw_zenoh's default."""
    parts = s.split(":")
    if len(parts) < 6:
        raise Rejected(f"invalid qos keyexpr {s!r}: {len(parts)} ':' parts")
    hist, dl, ls, lv = (p.split(",") for p in (parts[2], parts[3], parts[4], parts[5]))
    if len(hist) < 2 or len(dl) < 2 or len(ls) < 2 or len(lv) < 3:
        raise Rejected(f"invalid qos keyexpr {s!r}")

    def pick(table, v, default):
        if v == "":
            return default
        if v not in table:
            raise Rejected(f"invalid qos value {v!r} in {s!r}")
        return table[v]

    def num(v, default):
        if v == "":
            return default
        if not v.isdigit():
            raise Rejected(f"invalid qos number {v!r} in {s!r}")
        return int(v)

    return {"reliability": pick(_RELIABILITY, parts[0], DEFAULT_QOS["reliability"]),
            "durability": pick(_DURABILITY, parts[1], DEFAULT_QOS["durability"]),
            "history": pick(_HISTORY, hist[0], DEFAULT_QOS["history"]), "depth": num(hist[1], DEFAULT_QOS["depth"]),
            "deadline": (num(dl[0], None), num(dl[1], None)), "lifespan": (num(ls[0], None), num(ls[1], None)),
            "liveliness": pick(_LIVELINESS, lv[0], DEFAULT_QOS["liveliness"]),
            "lease": (num(lv[1], None), num(lv[2], None))}


@dataclass(frozen=True)
class Entity:
    keyexpr: str
    domain: int
    zid: str
    nid: str
    id: str
    kind: str
    enclave: str
    namespace: str
    node: str
    topic: str | None = None
    type: str | None = None
    type_hash: str | None = None
    qos: dict = field(default_factory=dict)

    @property
    def gid(self) -> bytes:
        return gid_of(self.keyexpr)


def parse_entity(keyexpr: str) -> Entity:
    """``Entity::make(keyexpr)``: :class:`Rejected` where upstream logs "Received invalid liveliness token"."""
    parts = keyexpr.split("/")
    if len(parts) < 9:
        raise Rejected(f"invalid liveliness token with {len(parts)}/9 parts: {keyexpr}")
    if any(p == "" for p in parts):
        raise Rejected(f"invalid liveliness token with empty parts: {keyexpr}")
    if parts[0] != "@ros2_lv":
        raise Rejected(f"liveliness token with invalid admin space: {keyexpr}")
    if parts[5] not in KINDS:
        raise Rejected(f"liveliness token with invalid entity {parts[5]}")
    if not parts[1].isdigit():
        raise Rejected(f"liveliness token with invalid domain {parts[1]!r}")
    dm = lambda p: p.replace("%", "/")  # noqa: E731  demangle_name
    common = dict(keyexpr=keyexpr, domain=int(parts[1]), zid=parts[2], nid=parts[3], id=parts[4], kind=parts[5],
                  enclave=dm(parts[6]), namespace=dm(parts[7]), node=dm(parts[8]))
    if parts[5] == "NN":
        return Entity(**common)
    if len(parts) < 13:
        raise Rejected("liveliness token for non-node entity without required parameters")
    return Entity(**common, topic=dm(parts[9]), type=dm(parts[10]), type_hash=dm(parts[11]),
                  qos=keyexpr_to_qos(parts[12]))


def topic_keyexpr(domain: int, topic: str, dds_type: str, type_hash: str) -> str:
    """``TopicInfo``'s data key: domain, the topic name with one leading and one trailing '/' stripped."""
    name = topic[1:] if topic.startswith("/") else topic
    name = name[:-1] if name.endswith("/") else name
    return f"{domain}/{name}/{dds_type}/{type_hash}"


# --- GID ----------------------------------------------------------------------------------------------
class _XXH128(ctypes.Structure):
    _fields_ = [("low64", ctypes.c_uint64), ("high64", ctypes.c_uint64)]


def _libxxhash():
    for name in ("libxxhash.so.0", ctypes.util.find_library("xxhash")):
        if not name:
            continue
        try:
            lib = ctypes.CDLL(name)
        except OSError:
            continue
        lib.XXH3_128bits.restype = _XXH128
        lib.XXH3_128bits.argtypes = [ctypes.c_char_p, ctypes.c_size_t]
        return lib
    return None


LIBXXHASH = _libxxhash()


def xxh3_128_reference(data: bytes) -> tuple[int, int] | None:
    """XXH3-128 by the reference C library, or None where it is not installed."""
    if LIBXXHASH is None:
        return None
    h = LIBXXHASH.XXH3_128bits(bytes(data), len(data))
    return h.low64, h.high64


def gid_of(keyexpr: str) -> bytes:
    h = xxh3_128_reference(keyexpr.encode())
    if h is None:  # no libxxhash here: the driver's own implementation, checked on xxHash's vectors
        from pi2_dist.robot.ros2 import xxh3_128

        h = xxh3_128(keyexpr.encode())
    return struct.pack("<QQ", *h)
