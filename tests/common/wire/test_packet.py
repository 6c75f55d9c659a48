"""Packet codec: round trips, golden bytes, every rejection reason, and fuzzing (decode never raises)."""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import random
import struct
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.errors import UserError
from common.wire import packet as P

GOLDEN = Path(__file__).parent / "golden"
KEY = bytes(range(32))


def _decode(data, key, session=None, window=None, counters=None, s2m=None):
    """``classify`` that counts: the packet, or None with its reason counted (as ``Link.receive`` does)."""
    res = P.classify(data, key, session, window, s2m)
    if counters is not None:
        counters.inc(res if isinstance(res, str) else "ok")
    return None if isinstance(res, str) else res


def pkt(**kw) -> P.Packet:
    base = dict(session=99, seq=1, send_ns=1000, wave=0.5, integral=1.5, sigma=2.0)
    base.update(kw)
    return P.Packet(**base)


def test_size_and_layout_offsets():
    b = P.encode(pkt(seq=0x0102030405060708, send_ns=77, wave=-3.0, echo_dwell_ns=5, flags=P.FLAG_ECHO), KEY)
    assert len(b) == P.SIZE == 128
    assert b[:4] == b"WTLP" and b[4] == 3 and b[5] == P.FLAG_ECHO and b[6:8] == b"\1\0"  # version 3, dof 1
    assert struct.unpack_from("<Q", b, 8)[0] == 99
    assert struct.unpack_from("<Q", b, 16)[0] == 0x0102030405060708
    assert struct.unpack_from("<Q", b, 24)[0] == 77
    assert struct.unpack_from("<d", b, 32)[0] == -3.0
    assert struct.unpack_from("<Q", b, 72)[0] == 5
    assert struct.unpack_from("<d", b, 80)[0] == 10.0  # b (default)
    assert b[112:] == hmac.new(KEY, b[:112], hashlib.sha256).digest()[:16]


def test_round_trip_keyed_and_insecure():
    p = pkt(flags=P.FLAG_SAFE | P.FLAG_ECHO, echo_seq=5, echo_send_ns=6, echo_dwell_ns=7)
    assert _decode(P.encode(p, KEY), KEY) == p
    assert _decode(P.encode(p, None), None) == p


def test_golden_files_decode_and_reencode_bytewise():
    meta = json.loads((GOLDEN / "packets.json").read_text())
    key = bytes.fromhex(meta["key_hex"])
    assert len(meta["packets"]) >= 4
    for name, fields in meta["packets"].items():
        raw = (GOLDEN / f"{name}.bin").read_bytes()
        k = key if fields.pop("keyed") else None
        got = _decode(raw, k)
        assert got is not None, name
        for f, v in fields.items():
            g = getattr(got, f)
            if isinstance(v, list):  # a multi-axis field
                assert list(g) == v, (name, f)
                assert [math.copysign(1, x) for x in g] == [math.copysign(1, x) for x in v], (name, f)
                continue
            assert g == v, (name, f)
            if isinstance(v, float):
                assert math.copysign(1, g) == math.copysign(1, v), (name, f)  # -0.0 survives
        assert P.encode(got, k) == raw, name
        # the other key setting refuses it
        assert _decode(raw, None if k else key) is None


def reason(data, key=KEY, **kw):
    c = P.Counters()
    assert _decode(data, key, counters=c, **kw) is None
    bad = [r for r in P.REASONS if c[r]]
    assert len(bad) == 1 and c.drops() == 1 and c["ok"] == 0
    return bad[0]


def test_each_rejection_reason():
    good = P.encode(pkt(), KEY)
    assert reason(good[:-1]) == "length"
    assert reason(good + b"x") == "length"
    assert reason(b"") == "length"
    assert reason(None) == "length"
    assert reason("a string") == "length"
    assert reason(b"XTLP" + good[4:]) == "magic"
    assert reason(good[:4] + b"\x01" + good[5:]) == "version"  # v1 (96 B) is refused by length first; v1 header here
    assert reason(good[:6] + b"\x00\x00" + good[8:]) == "reserved"  # dof 0
    assert reason(good[:6] + bytes([P.MAX_DOF + 1, 0]) + good[8:]) == "reserved"
    assert reason(good[:6] + b"\x02\x00" + good[8:]) == "length"  # says 2 axes, carries 1
    assert reason(good[:5] + b"\x80" + good[6:]) == "reserved"
    assert reason(good[:-1] + bytes([good[-1] ^ 1])) == "bad_tag"
    assert reason(good[:40] + bytes([good[40] ^ 1]) + good[41:]) == "bad_tag"
    assert reason(good, key=bytes(32)) == "bad_tag"
    assert reason(good, key=None) == "bad_tag"  # keyed packet at an insecure receiver
    assert reason(P.encode(pkt(), None)) == "bad_tag"  # untagged packet at a keyed receiver
    assert reason(good, session=100) == "session"
    assert reason(good, s2m=True) == "direction"
    assert reason(P.encode(pkt(flags=P.FLAG_S2M), KEY), s2m=False) == "direction"
    for bad in (math.nan, math.inf, -math.inf):
        for f in ("wave", "integral", "sigma", "b", "energy"):
            assert reason(P.encode(pkt(**{f: bad}), KEY)) == "non_finite"
    for f, bad in (("b", 0.0), ("b", -1.0), ("sigma", -0.5)):
        assert reason(P.encode(pkt(**{f: bad}), KEY)) == "bad_gain"
    # an authentic packet with another number of axes than ours
    three = P.encode(pkt(dof=3, wave=[1.0, 2.0, 3.0], integral=[0.0] * 3, energy=[0.0] * 3), KEY)
    c = P.Counters()
    res = P.classify(three, KEY, dof=1)
    assert res == "dof"
    c.inc(res)
    assert P.classify(good, KEY, dof=3) == "dof"
    assert not isinstance(P.classify(three, KEY, dof=3), str)
    # a non-finite or non-positive value on a further axis is refused like one on axis 0
    for f, bad, why in (("wave", math.nan, "non_finite"), ("energy", math.inf, "non_finite"), ("b", 0.0, "bad_gain")):
        arr = {"wave": [1.0, 2.0, 3.0], "integral": [0.0] * 3, "energy": [0.0] * 3, "b": [10.0] * 3}
        arr[f] = [arr[f][0], arr[f][1], bad]
        assert reason(P.encode(pkt(dof=3, **arr), KEY)) == why, f


@pytest.mark.parametrize("n", [1, 2, 3, 6, P.MAX_DOF])
def test_multi_axis_round_trip_and_size(n):
    import numpy as np

    rng = np.random.default_rng(n)
    w, i, e = rng.normal(size=n), rng.normal(size=n), rng.uniform(0, 1, n)
    b = rng.uniform(1, 50, n)
    p = pkt(dof=n, wave=w if n > 1 else float(w[0]), integral=i if n > 1 else float(i[0]),
            energy=e if n > 1 else float(e[0]), b=b if n > 1 else float(b[0]))
    d = P.encode(p, KEY)
    assert len(d) == P.size(n) == 128 + 32 * (n - 1)
    got = _decode(d, KEY)
    assert got.dof == n
    for f, v in (("wave", w), ("integral", i), ("energy", e), ("b", b)):
        np.testing.assert_array_equal(np.atleast_1d(getattr(got, f)), v)  # bit-exact: f64 on the wire
    assert P.encode(got, KEY) == d
    if n > 1:  # a scalar b is taken for every axis
        assert _decode(P.encode(p._replace(b=7.0), KEY), KEY).b.tolist() == [7.0] * n
        with pytest.raises(ValueError):
            P.encode(p._replace(wave=w[:-1]), KEY)
    with pytest.raises(ValueError):
        P.encode(p._replace(dof=0), KEY)


def test_replay_window_duplicates_too_old_and_out_of_order():
    w = P.ReplayWindow(8)
    c = P.Counters()

    def dec(seq):
        return _decode(P.encode(pkt(seq=seq), KEY), KEY, window=w, counters=c)

    assert dec(10) and dec(12) and dec(11)  # out of order within the window is fine for the codec
    assert dec(12) is None and c["duplicate"] == 1
    assert dec(4) is None and c["too_old"] == 1  # 12 - 4 = 8 >= window
    assert dec(5) is not None  # 12 - 5 = 7: inside, never seen
    assert dec(5) is None and c["duplicate"] == 2
    assert dec(1000) is not None and dec(12) is None and c["too_old"] == 2
    assert dec(0) is None  # far too old
    assert c["ok"] == 5


def test_codec_requires_key_unless_insecure():
    with pytest.raises(ValueError):
        P.Codec(1, None)
    with pytest.raises(ValueError):
        P.Codec(1, b"short")
    c = P.Codec(1, None, insecure=True)
    assert _decode(c.encode(pkt(session=1)), c.key, c.session, c.window, c.counters) is not None
    assert c.counters["tx"] == 1 and c.counters["ok"] == 1


def test_encode_rejects_out_of_range_fields():
    with pytest.raises(ValueError):
        P.encode(pkt(seq=-1), KEY)
    with pytest.raises(ValueError):
        P.encode(pkt(send_ns=1 << 64), KEY)
    with pytest.raises(ValueError):
        P.encode(pkt(flags=0x40), KEY)


def test_load_key(tmp_path, monkeypatch):
    kf = tmp_path / "k"
    kf.write_text(KEY.hex() + "\n")
    kf.chmod(0o600)
    assert P.load_key(kf) == KEY
    env_key = bytes(range(0xA0, 0xB4))
    monkeypatch.setenv("TELEOP_KEY", env_key.hex())
    assert P.load_key() == env_key
    assert P.load_key(kf) == KEY  # the file wins over the env var
    monkeypatch.delenv("TELEOP_KEY")
    with pytest.raises(UserError, match="TELEOP_KEY"):
        P.load_key()
    with pytest.raises(UserError, match="cannot read"):
        P.load_key(tmp_path / "missing")
    kf.write_text("not hex")
    with pytest.raises(UserError, match="hex"):
        P.load_key(kf)
    kf.write_text("abcd")
    with pytest.raises(UserError, match="too short"):
        P.load_key(kf)


@pytest.mark.parametrize("hexkey", ["00" * 16, "ab" * 20, "0102" * 16, "00" * 15 + "01"])
def test_weak_keys_refused(tmp_path, monkeypatch, hexkey):
    kf = tmp_path / "k"
    kf.write_text(hexkey)
    kf.chmod(0o600)
    with pytest.raises(UserError, match="weak key"):
        P.load_key(kf)
    monkeypatch.setenv("TELEOP_KEY", hexkey)
    with pytest.raises(UserError, match="weak key"):
        P.load_key()


@pytest.mark.parametrize("mode,ok", [(0o600, True), (0o400, True), (0o640, True), (0o644, False),
                                     (0o604, False), (0o602, False), (0o620, False), (0o666, False)])
def test_key_file_permissions(tmp_path, mode, ok):
    kf = tmp_path / "k"
    kf.write_text(KEY.hex())
    kf.chmod(mode)
    if ok:
        assert P.load_key(kf) == KEY
    else:
        with pytest.raises(UserError, match=r"(readable|writable) by others.*chmod 600"):
            P.load_key(kf)


FUZZ = settings(max_examples=10_000, deadline=None, suppress_health_check=[HealthCheck.too_slow])


_GENUINE = [P.encode(pkt(seq=s, wave=s * 0.1, flags=P.FLAG_ECHO, echo_seq=s), KEY) for s in range(4)]


@pytest.mark.slow
@FUZZ
@given(st.binary(min_size=0, max_size=200), st.sampled_from(_GENUINE), st.integers(0, 2**32),
       st.integers(1, 4), st.integers(-3, 3))
def test_fuzz_decode_never_raises_and_refuses_forgeries(data, raw, seed, nflips, resize):
    """10^4 examples, each: one random datagram and one mutated genuine packet; both refused, one reason."""
    c = P.Counters()
    w = P.ReplayWindow(64)
    assert _decode(data, KEY, session=99, window=w, counters=c) is None  # a 128-bit tag forged by chance: no
    assert c.drops() == 1
    # Mutations drawn from a seeded RNG: hypothesis explores seeds cheaply (drawing lists was much slower).
    rng = random.Random(seed)
    b = bytearray(raw)
    for i in rng.sample(range(P.SIZE), nflips):
        b[i] ^= rng.randrange(1, 256)
    if resize > 0:
        b += bytes(resize)
    elif resize < 0:
        del b[resize:]
    c = P.Counters()
    assert _decode(bytes(b), KEY, session=99, counters=c) is None
    assert c.drops() == 1


@settings(max_examples=300, deadline=None)
@given(st.integers(0, P.U64_MAX), st.integers(0, P.U64_MAX), st.floats(allow_nan=False, allow_infinity=False),
       st.floats(min_value=0.0, allow_infinity=False), st.integers(0, 15),
       st.floats(min_value=1e-300, allow_infinity=False), st.integers(0, P.U64_MAX))
def test_fuzz_round_trip(seq, t, wave, sigma, flags, b, epoch):
    p = pkt(seq=seq, send_ns=t, wave=wave, sigma=sigma, flags=flags, b=b, epoch=epoch, echo_epoch=epoch ^ 1)
    assert _decode(P.encode(p, KEY), KEY) == p
