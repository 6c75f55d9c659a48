"""The device link's CDR messages: round trips, byte layout, an independent reader/writer (mcap_ros2's
dynamic CDR codec, the one Foxglove's Python tools use), refusals by reason, and a fuzz that decode never
raises."""

from __future__ import annotations

import random
import struct

import numpy as np
import pytest

from common.wire import devicemsg as dm

mcap_ros2_dynamic = pytest.importorskip("mcap_ros2._dynamic")


def ros2_codec(type_name: str, text: str):
    dec = mcap_ros2_dynamic.generate_dynamic(type_name, text)[type_name]
    enc = mcap_ros2_dynamic.serialize_dynamic(type_name, text)[type_name]
    return dec, enc


@pytest.mark.parametrize("dof", [1, 2, 3, 7, 16])
def test_state_round_trip(dof):
    rng = np.random.default_rng(dof)
    x, xd, f = rng.normal(size=(3, dof))
    f[0] = np.nan  # an unmeasured external force is legal
    m, why = dm.decode_state(dm.encode_state(123456789012, 42, x, xd, f), dof)
    assert why is None
    assert (m.t_ns, m.seq) == (123456789012, 42)
    np.testing.assert_array_equal(m.x, x)
    np.testing.assert_array_equal(m.xdot, xd)
    np.testing.assert_array_equal(m.f_ext, f)  # NaN == NaN for assert_array_equal


@pytest.mark.parametrize("dof", [1, 3, 16])
def test_command_round_trip(dof):
    f = np.arange(dof) - 1.5
    for damping in (np.full(dof, 2.5), [7.0], []):
        m, why = dm.decode_command(dm.encode_command(5, 2**32 + 9, True, f, damping), dof)
        assert why is None
        assert (m.t_ns, m.seq, m.safe) == (5, 9, 1)  # seq wraps mod 2^32
        np.testing.assert_array_equal(m.force, f)
        np.testing.assert_array_equal(m.damping, damping)


def test_byte_layout_by_hand():
    """dof 3 state: header, t_ns@0, seq@8, x count@12 data@16, xdot count@40 pad data@48, f_ext count@72
    pad data@80: 104 body bytes."""
    b = dm.encode_state(1, 2, [1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0])
    assert b[:4] == b"\x00\x01\x00\x00"
    body = b[4:]
    assert len(body) == 104
    assert struct.unpack_from("<QII", body, 0) == (1, 2, 3)
    assert struct.unpack_from("<3d", body, 16) == (1.0, 2.0, 3.0)
    assert struct.unpack_from("<I", body, 40) == (3,)
    assert body[44:48] == b"\x00" * 4
    assert struct.unpack_from("<3d", body, 48) == (4.0, 5.0, 6.0)
    assert struct.unpack_from("<I", body, 72) == (3,)
    assert struct.unpack_from("<3d", body, 80) == (7.0, 8.0, 9.0)
    c = dm.encode_command(1, 2, False, [1.0], [])
    # t_ns@0 seq@8 safe@12, force count@16, data@24 (aligned to 8), damping count@32 (empty: no padding),
    # x_ref count@36, xdot_ref count@40 (both empty)
    assert len(c) - 4 == 44
    assert struct.unpack_from("<QIBxxxI4xdIII", c, 4) == (1, 2, 0, 1, 1.0, 0, 0, 0)
    c = dm.encode_command(1, 2, False, [1.0], [], [2.0], [3.0])
    # ... x_ref count@36, data@40 (aligned to 8), xdot_ref count@48, data@56
    assert len(c) - 4 == 64
    assert struct.unpack_from("<QIBxxxI4xdIIdI4xd", c, 4) == (1, 2, 0, 1, 1.0, 0, 1, 2.0, 1, 3.0)


@pytest.mark.parametrize("dof", [1, 3, 16])
def test_independent_decoder_reads_ours(dof):
    dec, _ = ros2_codec(dm.STATE_TYPE, dm.STATE_MSG)
    x = np.linspace(-1, 1, dof)
    m = dec(dm.encode_state(99, 7, x, 2 * x, 3 * x))
    assert (m.t_ns, m.seq) == (99, 7)
    assert list(m.x) == list(x) and list(m.xdot) == list(2 * x) and list(m.f_ext) == list(3 * x)
    dec, _ = ros2_codec(dm.COMMAND_TYPE, dm.COMMAND_MSG)
    for damping in (x + 2, [1.5], []):
        m = dec(dm.encode_command(11, 12, True, x, damping))
        assert (m.t_ns, m.seq, m.safe) == (11, 12, 1)
        assert list(m.force) == list(x) and list(m.damping) == list(np.asarray(damping, float))
        assert len(m.x_ref) == 0 and len(m.xdot_ref) == 0
    m = dec(dm.encode_command(11, 12, False, x, [], x / 2, x / 3))
    assert list(m.x_ref) == list(x / 2) and list(m.xdot_ref) == list(x / 3)


@pytest.mark.parametrize("dof", [1, 2, 3, 16])
def test_we_read_the_independent_encoder_and_match_it_byte_for_byte(dof):
    _, enc = ros2_codec(dm.STATE_TYPE, dm.STATE_MSG)
    x = [float(i) + 0.25 for i in range(dof)]
    theirs = bytes(enc({"t_ns": 2**63 + 5, "seq": 2**32 - 1, "x": x, "xdot": x[::-1], "f_ext": x}))
    assert theirs == dm.encode_state(2**63 + 5, 2**32 - 1, x, x[::-1], x)
    m, why = dm.decode_state(theirs, dof)
    assert why is None and m.t_ns == 2**63 + 5 and list(m.xdot) == x[::-1]
    _, enc = ros2_codec(dm.COMMAND_TYPE, dm.COMMAND_MSG)
    theirs = bytes(enc({"t_ns": 3, "seq": 4, "safe": 0, "force": x, "damping": [], "x_ref": [], "xdot_ref": []}))
    assert theirs == dm.encode_command(3, 4, False, x, [])
    m, why = dm.decode_command(theirs, dof)
    assert why is None and list(m.force) == x and m.damping.size == 0 and m.x_ref.size == 0
    ref = [v / 4 for v in x]
    theirs = bytes(enc({"t_ns": 3, "seq": 4, "safe": 1, "force": x, "damping": [2.0], "x_ref": ref, "xdot_ref": x}))
    assert theirs == dm.encode_command(3, 4, True, x, [2.0], ref, x)
    m, why = dm.decode_command(theirs, dof)
    assert why is None and list(m.x_ref) == ref and list(m.xdot_ref) == x


def test_refusals_by_reason():
    good = dm.encode_state(1, 1, [0.0] * 3, [0.0] * 3, [0.0] * 3)
    assert dm.decode_state(good, 3)[1] is None
    assert dm.decode_state(good[:-1], 3) == (None, "length")  # truncated
    assert dm.decode_state(good + b"\x00" * 3, 3)[1] is None  # a writer's end padding to 4 bytes
    assert dm.decode_state(good + b"\x00" * 4, 3) == (None, "length")  # anything more is another message
    assert dm.decode_state(b"\x00\x00\x00\x00" + good[4:], 3) == (None, "header")  # big-endian CDR
    assert dm.decode_state(b"", 3) == (None, "length")
    assert dm.decode_state(good, 2) == (None, "dof")
    ragged = dm.encode_state(1, 1, [0.0] * 3, [0.0] * 2, [0.0] * 3)
    assert dm.decode_state(ragged, None)[1] is None and dm.decode_state(ragged, 3) == (None, "dof")
    for bad in ([np.nan, 0, 0], [np.inf, 0, 0]):
        assert dm.decode_state(dm.encode_state(1, 1, bad, [0.0] * 3, [0.0] * 3), 3) == (None, "value")
        assert dm.decode_state(dm.encode_state(1, 1, [0.0] * 3, bad, [0.0] * 3), 3) == (None, "value")
    assert dm.decode_state(dm.encode_state(1, 1, [0.0] * 3, [0.0] * 3, [np.inf, 0, 0]), 3) == (None, "value")
    huge = bytearray(good)
    struct.pack_into("<I", huge, 4 + 12, dm.MAX_LEN + 1)  # x's count beyond the bound
    assert dm.decode_state(bytes(huge), None) == (None, "length")
    # commands
    assert dm.decode_command(dm.encode_command(1, 1, False, [1.0, 2.0], [1.0, 2.0]), 2)[1] is None
    assert dm.decode_command(dm.encode_command(1, 1, False, [1.0, 2.0], [1.0, 2.0, 3.0]), 2) == (None, "dof")
    assert dm.decode_command(dm.encode_command(1, 1, False, [1.0], []), 2) == (None, "dof")
    assert dm.decode_command(dm.encode_command(1, 1, False, [np.nan, 1.0], []), 2) == (None, "value")
    assert dm.decode_command(dm.encode_command(1, 1, False, [0.0, 1.0], [-1.0]), 2) == (None, "value")
    c = bytearray(dm.encode_command(1, 1, False, [0.0, 1.0], []))
    c[4 + 12] = 2  # safe must be 0 or 1
    assert dm.decode_command(bytes(c), 2) == (None, "value")
    assert dm.decode_command(memoryview(dm.encode_command(1, 1, True, [0.0], [])), 1)[1] is None
    # the set-point: dof values or none, both alike, finite
    assert dm.decode_command(dm.encode_command(1, 1, False, [0.0, 1.0], [], [1.0, 2.0], [0.0, 0.0]), 2)[1] is None
    assert dm.decode_command(dm.encode_command(1, 1, False, [0.0, 1.0], [], [1.0], [0.0]), 2) == (None, "dof")
    assert dm.decode_command(dm.encode_command(1, 1, False, [0.0, 1.0], [], [1.0, 2.0], []), 2) == (None, "dof")
    assert dm.decode_command(dm.encode_command(1, 1, False, [0.0, 1.0], [], [1.0, np.nan], [0.0, 0.0]),
                             2) == (None, "value")
    assert dm.decode_command(dm.encode_command(1, 1, False, [0.0, 1.0], [], [1.0, 2.0], [np.inf, 0.0]),
                             2) == (None, "value")
    assert dm.decode_command(12345, 1) == (None, "length")  # not bytes at all


def test_damping_and_axes_helpers():
    m, _ = dm.decode_command(dm.encode_command(1, 1, False, [1.0, 2.0, 3.0], [4.0]), 3)
    np.testing.assert_array_equal(dm.damping_of(m, 3), [4.0, 4.0, 4.0])
    m, _ = dm.decode_command(dm.encode_command(1, 1, False, [1.0, 2.0, 3.0], []), 3)
    assert dm.damping_of(m, 3) == 0.0
    m, _ = dm.decode_command(dm.encode_command(1, 1, False, [1.0], [2.0]), 1)
    assert dm.damping_of(m, 1) == 2.0 and isinstance(dm.damping_of(m, 1), float)
    assert dm.as_axes(m.force, 1) == 1.0 and isinstance(dm.as_axes(m.force, 1), float)


def test_fuzz_decode_never_raises():
    """Random bytes, truncations and bit flips of valid messages: always (msg, None) or (None, reason)."""
    rnd = random.Random(12)
    seeds = [dm.encode_state(rnd.getrandbits(64), rnd.getrandbits(32), [1.0] * d, [2.0] * d, [3.0] * d)
             for d in (1, 3, 16)]
    seeds += [dm.encode_command(1, 2, d % 2 == 0, [1.0] * d, [0.5] * (d % 3)) for d in (1, 3, 16)]
    reasons = set()
    for i in range(20000):
        kind = i % 3
        if kind == 0:
            data = bytes(rnd.getrandbits(8) for _ in range(rnd.randrange(0, 160)))
            if rnd.random() < 0.5:
                data = b"\x00\x01\x00\x00" + data
        else:
            s = bytearray(rnd.choice(seeds))
            if kind == 1:
                s = s[: rnd.randrange(0, len(s) + 1)]
            else:
                for _ in range(rnd.randrange(1, 4)):
                    j = rnd.randrange(len(s))
                    s[j] ^= 1 << rnd.randrange(8)
            data = bytes(s)
        for dof in (None, 1, 3, 16):
            for fn in (dm.decode_state, dm.decode_command):
                m, why = fn(data, dof)
                assert (m is None) != (why is None)
                assert why is None or why in dm.REASONS
                reasons.add(why)
    assert {"header", "length", "dof", "value"} <= reasons  # the fuzz reached every refusal
