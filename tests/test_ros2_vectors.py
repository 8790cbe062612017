"""Byte-for-byte vectors for what pi2_dist.robot.ros2 puts on a ROS 2 robot's Zenoh network: data keys,
liveliness tokens, QoS fields, GIDs, attachments and CDR messages. Each vector says where it comes from; the
driver (pi2_dist.robot.ros2) and the stand-in's model of rmw_zenoh (tests/support/ros2_upstream.py, written
from rmw_zenoh's sources) are both checked on them.

Sources (public repositories, read for this file):
- ros2/rmw_zenoh ``docs/design.md`` (the copy released with rmw_zenoh 0.6.x/0.2.x): "Topic and Service name
  mapping", "Graph Cache" examples, and the attachment layout of "Publishers";
- rmw_zenoh_cpp ``src/detail/attachment_helpers.cpp`` of Jazzy 0.2.0–0.2.3 (labelled) and 0.2.4–0.2.10,
  Kilted 0.6.0–0.6.7, Rolling 0.6.0–0.12.0 (unlabelled), ``liveliness_utils.cpp`` (tokens, QoS, GID),
  ``qos.cpp`` (defaults), ``simplified_xxhash3.cpp``;
- zenoh-cpp ``include/zenoh/api/ext/serialization.hxx`` (``std::array`` = LEB128 length + elements);
- Cyan4973/xxHash ``cli/xsum_sanity_check.c`` (XXH3-128 test vectors);
- ternaris/rosbags ``tests/test_serde.py`` (CDR messages written by an independent implementation).
"""

from __future__ import annotations

import random
import struct

import pytest

from pi2_dist.robot import ros2
from support import ros2_upstream as up

# --- data keys: rmw_zenoh docs/design.md, "Topic and Service name mapping to Zenoh key expressions" ------------
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
ADD_TWO_INTS_HASH = "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"
KEYS = [
    ((0, "/chatter", "std_msgs/msg/String", STRING_HASH),
     "0/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH),
    ((0, "/robot1/chatter", "std_msgs/msg/String", STRING_HASH),
     "0/robot1/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH),
    ((2, "/add_two_ints", "example_interfaces/srv/AddTwoInts", ADD_TWO_INTS_HASH),
     "2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/" + ADD_TWO_INTS_HASH),
]


@pytest.mark.parametrize("args, key", KEYS)
def test_topic_keys_are_the_design_notes_examples(args, key):
    domain, topic, ros_type, h = args
    assert ros2.topic_key(domain, topic, ros_type, h) == key
    assert up.topic_keyexpr(domain, topic, ros2.dds_type_name(ros_type), h) == key


# --- liveliness tokens: rmw_zenoh docs/design.md, "Graph Cache" (demo_nodes_cpp talker/listener, add_two_ints) -----
LISTENER_NN = "@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
LISTENER_MS = ("@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
               + STRING_HASH + "/::,10:,:,:,,")
TALKER_MP = ("@ros2_lv/0/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
             + STRING_HASH + "/::,7:,:,:,,")
SERVER_SS = ("@ros2_lv/0/f9980ee0495eaafb3e38f0d19e2eae12/0/10/SS/%/%/add_two_ints_server/%add_two_ints/"
             "example_interfaces::srv::dds_::AddTwoInts_/" + ADD_TWO_INTS_HASH + "/::,10:,:,:,,")
CLIENT_SC = ("@ros2_lv/0/e1dc8d1b45ae8717fce78689cc655685/0/10/SC/%/%/add_two_ints_client/%add_two_ints/"
             "example_interfaces::srv::dds_::AddTwoInts_/" + ADD_TWO_INTS_HASH + "/::,10:,:,:,,")


def test_node_token_is_the_design_notes_listener():
    assert ros2.node_token(0, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "listener") == LISTENER_NN
    e = up.parse_entity(LISTENER_NN)
    assert (e.kind, e.enclave, e.namespace, e.node, e.nid, e.id) == ("NN", "/", "/", "listener", "0", "0")


@pytest.mark.parametrize("zid, kind, node, topic, ros_type, h, depth, token", [
    ("aac3178e146ba6f1fc6e6a4085e77f21", "MS", "listener", "/chatter", "std_msgs/msg/String", STRING_HASH, 10,
     LISTENER_MS),
    ("8b20917502ee955ac4476e0266340d5c", "MP", "talker", "/chatter", "std_msgs/msg/String", STRING_HASH, 7, TALKER_MP),
    ("f9980ee0495eaafb3e38f0d19e2eae12", "SS", "add_two_ints_server", "/add_two_ints",
     "example_interfaces/srv/AddTwoInts", ADD_TWO_INTS_HASH, 10, SERVER_SS),
    ("e1dc8d1b45ae8717fce78689cc655685", "SC", "add_two_ints_client", "/add_two_ints",
     "example_interfaces/srv/AddTwoInts", ADD_TWO_INTS_HASH, 10, CLIENT_SC),
])
def test_entity_tokens_are_the_design_notes_examples(zid, kind, node, topic, ros_type, h, depth, token):
    got = ros2.entity_token(0, zid, 0, 10, kind, node, topic, ros2.dds_type_name(ros_type), h,
                            ros2.qos_keyexpr(depth=depth))
    assert got == token
    e = up.parse_entity(token)
    assert (e.kind, e.node, e.topic, e.type, e.type_hash) == (kind, node, topic, ros2.dds_type_name(ros_type), h)
    assert e.qos["reliability"] == "reliable" and e.qos["durability"] == "volatile" and e.qos["depth"] == depth


def test_a_namespaced_node_mangles_every_slash():
    # liveliness_utils.cpp mangle_name: each '/' → '%' (namespace "/robot1/arm" → "%robot1%arm")
    tok = ros2.entity_token(3, "0123abcd", 0, 4, "MP", "pi2_robot_worker", "/robot1/arm/joint_trajectory",
                            ros2.dds_type_name(ros2.TRAJECTORY_TYPE), "TypeHashNotSupported", ros2.qos_keyexpr(),
                            namespace="/robot1/arm")
    assert tok == ("@ros2_lv/3/0123abcd/0/4/MP/%/%robot1%arm/pi2_robot_worker/%robot1%arm%joint_trajectory/"
                   "trajectory_msgs::msg::dds_::JointTrajectory_/TypeHashNotSupported/::,:,:,:,,")
    e = up.parse_entity(tok)
    assert e.namespace == "/robot1/arm" and e.topic == "/robot1/arm/joint_trajectory"


# QoS fields: the first two are design.md's; the others follow qos_to_keyexpr (liveliness_utils.cpp) with the
# rmw/types.h values (RELIABLE 1, BEST_EFFORT 2; TRANSIENT_LOCAL 1, VOLATILE 2; KEEP_LAST 1, KEEP_ALL 2) and
# qos.cpp's defaults (reliable, volatile, keep-last 42): derived, not quoted
QOS = [
    (dict(depth=10), "::,10:,:,:,,"),
    (dict(depth=7), "::,7:,:,:,,"),
    (dict(), "::,:,:,:,,"),
    (dict(history=ros2.KEEP_ALL), "::2,:,:,:,,"),
    (dict(reliability=ros2.BEST_EFFORT, durability=ros2.TRANSIENT_LOCAL, depth=1), "2:1:,1:,:,:,,"),
    (dict(depth=10, explicit_durability=True), ":2:,10:,:,:,,"),  # the driver's: volatile written out
    (dict(history=ros2.KEEP_ALL, explicit_durability=True), ":2:2,:,:,:,,"),
]


@pytest.mark.parametrize("kw, s", QOS)
def test_qos_fields(kw, s):
    assert ros2.qos_keyexpr(**kw) == s
    q = up.keyexpr_to_qos(s)
    want = {"reliability": {1: "reliable", 2: "best_effort"}[kw.get("reliability", 1)],
            "durability": {1: "transient_local", 2: "volatile"}[kw.get("durability", 2)],
            "history": {1: "keep_last", 2: "keep_all"}[kw.get("history", 1)], "depth": kw.get("depth", 42)}
    assert {k: q[k] for k in want} == want


def test_tokens_upstream_would_refuse_are_refused():
    with pytest.raises(ValueError, match="empty"):
        ros2.entity_token(0, "z", 0, 1, "MP", "n", "/t", "T", "", "::,:,:,:,,")
    for bad in ("@ros2_lv/0/z/0/0/NN/%/%", "@ros2_lv/0/z/0/0/XX/%/%/n", "@ros2/0/z/0/0/NN/%/%/n",
                "@ros2_lv/0/z/0/0/NN/%//n", LISTENER_MS.rsplit("/", 1)[0], LISTENER_MS.replace("::,10:", "::,ten:")):
        with pytest.raises(up.Rejected):
            up.parse_entity(bad)
    for name in ("9lives", "pi2-worker", "a/b", ""):
        with pytest.raises(ValueError, match="not a valid ROS 2 name"):
            ros2._check_name("node", name)


# --- XXH3-128: xxHash cli/xsum_sanity_check.c, XSUM_XXH128_testdata (seed 0 rows), on its sanity buffer ---------
def sanity_buffer(n: int) -> bytes:
    """xsum_sanity_check.c fillTestBuffer: byteGen = PRIME32; buffer[i] = byteGen >> 56; byteGen *= PRIME64."""
    out, g = bytearray(), 2654435761
    for _ in range(n):
        out.append(g >> 56)
        g = (g * 11400714785074694797) & ((1 << 64) - 1)
    return bytes(out)


XXH128 = [  # (len, low64, high64): one per code path of XXH3_128bits
    (0, 0x6001C324468D497F, 0x99AA06D3014798D8), (1, 0xC44BDFF4074EECDB, 0xA6CD5E9392000F6A),
    (6, 0x3E7039BDDA43CFC6, 0x082AFE0B8162D12A), (12, 0x061A192713F69AD9, 0x6E3EFD8FC7802B18),
    (24, 0x1E7044D28B1B901D, 0x0CE966E4678D3761), (48, 0xF942219AED80F67B, 0xA002AC4E5478227E),
    (81, 0x5E8BAFB9F95FB803, 0x4952F58181AB0042), (222, 0xF1AEBD597CEC6B3A, 0x337E09641B948717),
    (403, 0xCDEB804D65C6DEA4, 0x1B6DE21E332DD73D), (512, 0x617E49599013CB6B, 0x18D2D110DCC9BCA1),
    (2048, 0xDD59E2C3A5F038E0, 0xF736557FD47073A5), (2240, 0x6E73A90539CF2948, 0xCCB134FBFA7CE49D),
    (2367, 0xCB37AEB9E5D361ED, 0xE89C0F6FF369B427),
]


@pytest.mark.parametrize("n, low, high", XXH128)
def test_xxh3_128_matches_xxhash_test_vectors(n, low, high):
    assert ros2.xxh3_128(sanity_buffer(n)) == (low, high)


@pytest.mark.skipif(up.LIBXXHASH is None, reason="no libxxhash (the reference C xxHash) on this machine")
def test_xxh3_128_matches_the_reference_library_on_random_input():
    rng = random.Random(7)
    for n in [*range(0, 300), 1023, 1024, 1025, 2049, 4100]:
        d = bytes(rng.randrange(256) for _ in range(n))
        assert ros2.xxh3_128(d) == up.xxh3_128_reference(d), n


# GIDs of design.md's tokens: liveliness_utils.cpp Entity() hashes the whole key expression with
# simplified_XXH3_128bits and memcpy's low64 then high64 (little-endian hosts). The hex values were computed with
# the reference C xxHash (libxxhash 0.8.3, XXH3_128bits) on these exact strings — not quoted from upstream, which
# prints no GID in its docs.
GIDS = [
    (LISTENER_NN, "5bd72f4daf53c0bb00c7394e7fc19547"),
    (LISTENER_MS, "f15f21d2fafc22891bb0db868309bfcb"),
    (TALKER_MP, "eb85fa883b7846dc448a4501890ad062"),
]


@pytest.mark.parametrize("token, gid", GIDS)
def test_gid_is_xxh3_128_of_the_token(token, gid):
    assert ros2.entity_gid(token).hex() == gid
    assert up.gid_of(token).hex() == gid


# --- attachments -------------------------------------------------------------------------------------------
# The talker's first message, stamped 1745000000.123456789 s: rmw_zenoh docs/design.md "Publishers" (8 bytes sequence number
# LE, 8 bytes timestamp LE, 1 byte GID length = 16, 16 bytes GID); attachment_helpers.cpp ≥ Jazzy 0.2.4 /
# Rolling 0.6.0 serializes int64, int64, std::array<uint8_t,16> with zenoh::ext::Serializer.
TS = 1_745_000_000_123_456_789
TALKER_GID = bytes.fromhex("eb85fa883b7846dc448a4501890ad062")
CURRENT = bytes.fromhex("0100000000000000" "154d6a34417c3718" "10" "eb85fa883b7846dc448a4501890ad062")
# The same in Jazzy 0.2.0–0.2.3's format: serializer.serialize(std::string("sequence_number")) before each value
# (a zenoh string: LEB128 length, then the bytes).
LEGACY = bytes.fromhex("0f" + b"sequence_number".hex() + "0100000000000000"
                       "10" + b"source_timestamp".hex() + "154d6a34417c3718"
                       "0a" + b"source_gid".hex() + "10" + "eb85fa883b7846dc448a4501890ad062")


def test_the_current_attachment_is_33_bytes_as_the_design_notes_lay_it_out():
    assert len(CURRENT) == ros2.ATTACHMENT_SIZE == 33 and struct.unpack_from("<qqB", CURRENT) == (1, TS, 16)
    assert ros2.attachment(1, TALKER_GID, TS) == CURRENT
    assert ros2.read_attachment(CURRENT) == (1, TS, TALKER_GID)
    a = up.decode_attachment(CURRENT)
    assert (a.sequence_number, a.source_timestamp, a.source_gid) == (1, TS, TALKER_GID)


def test_the_legacy_attachment_is_77_bytes_with_labels():
    assert len(LEGACY) == ros2.LEGACY_ATTACHMENT_SIZE == 77
    assert ros2.attachment(1, TALKER_GID, TS, legacy=True) == LEGACY
    assert ros2.read_attachment(LEGACY, legacy=True) == (1, TS, TALKER_GID)
    a = up.decode_attachment(LEGACY, legacy=True)
    assert (a.sequence_number, a.source_timestamp, a.source_gid) == (1, TS, TALKER_GID)


def test_zenohs_own_serializer_writes_the_same_bytes():
    # zenoh-python's z_serialize is zenoh-ext's format, the one zenoh-cpp's ext::Serializer writes
    ze = pytest.importorskip("zenoh.ext")
    assert ze.z_serialize((ze.Int64(1), ze.Int64(TS), TALKER_GID)).to_bytes() == CURRENT
    assert ze.z_serialize(("sequence_number", ze.Int64(1), "source_timestamp", ze.Int64(TS), "source_gid",
                           TALKER_GID)).to_bytes() == LEGACY


BAD_FOR_CURRENT = {
    "legacy": LEGACY,
    "short": CURRENT[:-1],
    "trailing byte": CURRENT + b"\x00",
    "15-byte GID": CURRENT[:16] + b"\x0f" + CURRENT[17:32],
    "no GID length": CURRENT[:16] + CURRENT[17:] + b"\x00",
    "empty": b"",
}


@pytest.mark.parametrize("what", sorted(BAD_FOR_CURRENT))
def test_a_current_reader_rejects_everything_else(what):
    data = BAD_FOR_CURRENT[what]
    with pytest.raises(ValueError):
        ros2.read_attachment(data)
    with pytest.raises(up.Rejected):
        up.decode_attachment(data)


def test_a_legacy_reader_rejects_the_current_format_and_the_formats_are_told_apart():
    for data in (CURRENT, LEGACY[:-1], LEGACY + b"\x00", LEGACY.replace(b"source_gid", b"source_gix")):
        with pytest.raises(ValueError):
            ros2.read_attachment(data, legacy=True)
        with pytest.raises(up.Rejected):
            up.decode_attachment(data, legacy=True)
    with pytest.raises(up.Rejected, match="Unable to obtain attachment"):
        up.decode_attachment(None)
    assert [ros2.attachment_format(x) for x in (CURRENT, LEGACY, None, b"\x01")] == ["current", "legacy", "none",
                                                                                   "unknown"]
    # what the stand-in publishes is what rmw_zenoh would
    assert up.encode_attachment(1, TS, TALKER_GID) == CURRENT
    assert up.encode_attachment(1, TS, TALKER_GID, legacy=True) == LEGACY


def test_upstreams_reader_on_the_other_format_fails_as_rmw_zenoh_would():
    # a current rmw_zenoh reading a legacy attachment: int64 "\x0fsequenc", int64 "e_number", then a GID length
    # read from the low byte of the legacy sequence number (1 here): "Incorrect sequence size"
    with pytest.raises(up.Rejected, match="Incorrect sequence size: 1"):
        up.decode_attachment(LEGACY)
    # a legacy rmw_zenoh reading a current one: the first "label" is 1 byte long ("\x00"): not sequence_number
    with pytest.raises(up.Rejected, match="sequence_number is not found"):
        up.decode_attachment(CURRENT, legacy=True)


# --- CDR -----------------------------------------------------------------------------------------------
# rosbags tests/test_serde.py MSG_JOINT: a trajectory_msgs/msg/JointTrajectory, little-endian CDR (encapsulation
# 00 01 00 00), header stamp 708 s 256 ns, frame 'bar', joints 'a' and 'b', no points; the 3 trailing bytes are
# rosbags' "garbage" (its test compares the serialization with the prefix)
ROSBAGS_JOINT = (b"\x00\x01\x00\x00" b"\xc4\x02\x00\x00\x00\x01\x00\x00" b"\x04\x00\x00\x00bar\x00"
                 b"\x02\x00\x00\x00" b"\x02\x00\x00\x00a\x00" b"\x00\x00" b"\x02\x00\x00\x00b\x00" b"\x00\x00"
                 b"\x00\x00\x00\x00" b"\x00\x00\x00")
# rosbags MSG_MAGN: sensor_msgs/msg/MagneticField; float64s after a string are aligned to 8 counted from the end
# of the encapsulation header (6 padding bytes after 'foo42\0')
_ONE, _ZERO, _X128 = b"\x00\x00\x00\x00\x00\x00\xf0\x3f", b"\x00" * 8, b"\x00\x00\x00\x00\x00\x00\x60\x40"
ROSBAGS_MAGN = (b"\x00\x01\x00\x00" + b"\xc4\x02\x00\x00\x00\x01\x00\x00" + b"\x06\x00\x00\x00foo42\x00" + b"\x00" * 6
                + _X128 * 3 + _ONE + _ZERO * 3 + _ONE + _ZERO * 3 + _ONE)
# derived by hand from the same CDR rules (not quoted): one JointTrajectoryPoint, positions [1.5] at 0.5 µs —
# its float64 starts at payload offset 40 (4 padding bytes after the sequence length at 32), an empty sequence
# adds no padding, Duration is two 4-byte ints
HAND_TRAJECTORY = bytes.fromhex(
    "00010000" "01000000" "02000000" "02000000" "6600" "0000" "01000000" "02000000" "6a00" "0000"
    "01000000" "01000000" "00000000" "000000000000f83f" "00000000" "00000000" "00000000" "00000000" "f4010000")
# and a JointState: header (1 s, 2 ns, ''), name ['a'], position [0.5], no velocity or effort
HAND_JOINT_STATE = bytes.fromhex(
    "00010000" "01000000" "02000000" "01000000" "00" "000000" "01000000" "02000000" "6100" "0000" "01000000"
    "000000000000e03f" "00000000" "00000000")


def test_cdr_joint_trajectory_is_rosbags_vector():
    pytest.importorskip("pycdr2")
    M = ros2.msg
    jt = M("JointTrajectory")(M("Header")(M("Time")(708, 256), "bar"), ["a", "b"], [])
    assert jt.serialize() == ROSBAGS_JOINT[:-3]
    assert M("JointTrajectory").deserialize(ROSBAGS_JOINT) == jt


def test_cdr_alignment_of_float64_is_rosbags_magnetic_field():
    pytest.importorskip("pycdr2")
    from support.ros2_cdr_types import MagneticField, Vector3

    M = ros2.msg
    mf = MagneticField(M("Header")(M("Time")(708, 256), "foo42"), Vector3(128.0, 128.0, 128.0),
                       [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0])
    assert mf.serialize() == ROSBAGS_MAGN
    assert MagneticField.deserialize(ROSBAGS_MAGN) == mf


def test_cdr_of_the_driver_messages_by_hand():
    pytest.importorskip("pycdr2")
    assert ros2.trajectory(["f"], [[1.5]], times=[5e-7]).startswith(bytes.fromhex("00010000"))
    M = ros2.msg
    jt = M("JointTrajectory")(M("Header")(M("Time")(1, 2), "f"), ["j"],
                              [M("JointTrajectoryPoint")([1.5], [], [], [], M("Duration")(0, 500))])
    assert jt.serialize() == HAND_TRAJECTORY
    js = M("JointState")(M("Header")(M("Time")(1, 2), ""), ["a"], [0.5], [], [])
    assert js.serialize() == HAND_JOINT_STATE and M("JointState").deserialize(HAND_JOINT_STATE) == js
    # what the driver sends: header stamp 0 (start now), names, one point per sample at (t+1)·dt
    got = M("JointTrajectory").deserialize(ros2.trajectory(["j1", "j2"], [[0.1, 0.2], [0.3, 0.4]],
                                                           [[1.0, 2.0], [3.0, 4.0]], None, [0.01, 1.999999999]))
    assert (got.header.stamp.sec, got.header.stamp.nanosec, got.header.frame_id) == (0, 0, "")
    assert list(got.joint_names) == ["j1", "j2"] and [list(p.positions) for p in got.points] == [[0.1, 0.2], [0.3, 0.4]]
    assert [(p.time_from_start.sec, p.time_from_start.nanosec) for p in got.points] == [(0, 10_000_000),
                                                                                        (1, 999_999_999)]
    assert list(got.points[0].velocities) == [1.0, 2.0] and list(got.points[0].accelerations) == []


def test_cdr_string_is_rosbags_string_field():
    # rosbags tests/test_serde.py test_ros1_to_cdr, test_msgs/msg/dynamic_s_64: the CDR of a string field 'X' is
    # 02 00 00 00 'X' 00 after the encapsulation header (length counts the NUL); a std_msgs/msg/String is that alone
    assert ros2.string_message("X") == b"\x00\x01\x00\x00" b"\x02\x00\x00\x00X\x00"
    pycdr2 = pytest.importorskip("pycdr2")  # noqa: F841
    M = ros2.msg
    # the same rule, through pycdr2, inside the driver's Header
    assert M("Header")(M("Time")(0, 0), "X").serialize()[12:] == b"\x02\x00\x00\x00X\x00"
