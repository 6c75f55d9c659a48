"""Our hand-written CDR encoder (struct.pack at the computed alignment) vs mcap_ros2's writer, same rows.

The issue's rule: keep ours only if it stays faster than the library in `make bench` and passes the
conformance test (tests/integration/test_conformance.py decodes every logged message with mcap_ros2).
Both write the /master/state row (18 fields) into an MCAP file in memory with the same chunking and
compression; measured: encode + add_message per row, best of 5 interleaved rounds, plus a byte-for-byte
check that the two encoders produce the same CDR payload.
"""

from __future__ import annotations

import io
import time

from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from bench import ratio
from common.io import logschema
from common.io.mcaplog import CDR_HEADER, cdr_layout

N = 20_000
ROUNDS = 5
TOPIC = "/master/state"


def _rows():
    names = [n for n, _ in logschema.fields(TOPIC)]
    rows = []
    for i in range(N):
        d = {n: 0 for n in names}
        d.update(t_ns=10**12 + i * 10**6, seq=i, peer_seq=max(i - 20, 0), peer_send_ns=10**12 + i * 10**6 - 7,
                 x=i * 1e-4, xdot=0.3, f=1.25, wave_out=0.5, wave_in=0.4, wave_used=0.41, int_out=i * 1e-3,
                 int_in=i * 1e-3, int_used=i * 1e-3, delta=1e-6, sigma=1.0, f_h=2.0, flags=0, has_peer=1)
        rows.append(d)
    return names, rows


def ours(names, rows) -> tuple[float, bytes]:
    import struct

    fmt, _, _ = cdr_layout(logschema.fields(TOPIC))
    st = struct.Struct(fmt)
    buf = io.BytesIO()
    w = McapWriter(buf, compression=CompressionType.ZSTD)
    w.start(profile="ros2", library="bench")
    sid = w.register_schema(logschema.TOPICS[TOPIC].schema, "ros2msg", logschema.ros2msg(TOPIC).encode())
    cid = w.register_channel(TOPIC, "cdr", sid)
    tuples = [tuple(r[n] for n in names) for r in rows]  # the cores hand the logger tuples
    t0 = time.process_time()
    for r in tuples:
        w.add_message(cid, log_time=r[0], publish_time=r[0], data=CDR_HEADER + st.pack(*r))
    dt = time.process_time() - t0
    w.finish()
    return dt / N * 1e6, CDR_HEADER + st.pack(*tuples[7])


def library(names, rows) -> tuple[float, bytes]:
    from types import SimpleNamespace

    from mcap_ros2._dynamic import serialize_dynamic
    from mcap_ros2.writer import Writer

    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.ZSTD)
    schema = w.register_msgdef(logschema.TOPICS[TOPIC].schema, logschema.ros2msg(TOPIC))
    msgs = [SimpleNamespace(**r) for r in rows]
    t0 = time.process_time()
    for m in msgs:
        w.write_message(TOPIC, schema, m, log_time=m.t_ns, publish_time=m.t_ns)
    dt = time.process_time() - t0
    w.finish()
    enc = serialize_dynamic(schema.name, schema.data.decode())[schema.name]
    return dt / N * 1e6, enc(msgs[7])


def main() -> int:
    names, rows = _rows()
    a, b = [], []
    for _ in range(ROUNDS):
        us, pa = ours(names, rows)
        a.append(us)
        us, pb = library(names, rows)
        b.append(us)
    same = pa == pb
    best_a, best_b = min(a), min(b)
    ok = same and best_a < best_b
    print(f"bench_cdr: {TOPIC} rows ({len(names)} fields), {N} per round, best of {ROUNDS}, CPU time: ours "
          f"{best_a:.2f} us/msg, mcap_ros2 writer {best_b:.2f} us/msg, ratio {ratio(best_b, best_a)}; "
          f"payloads identical: {same}; keep ours: {'yes' if ok else 'NO'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
