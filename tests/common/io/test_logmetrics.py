"""common.io.logmetrics: the causal alignment on logged state rows (each receiver tick against the sender's
tick that sent the packet it holds, by sequence number), on hand-made rows with a known answer."""

from __future__ import annotations

import numpy as np
import pytest

from common.io.logmetrics import causal_error, held_rows


def rows(seq, peer_seq, f, has_peer=None, f_name="f") -> np.ndarray:
    names = ["seq", "peer_seq", f_name] + ([] if has_peer is None else ["has_peer"])
    cols = [np.asarray(seq, np.uint64), np.asarray(peer_seq, np.uint64), np.asarray(f, float)]
    if has_peer is not None:
        cols.append(np.asarray(has_peer, np.uint8))
    return np.rec.fromarrays(cols, names=names)


def test_each_tick_is_compared_with_the_tick_that_sent_its_packet():
    # the sender's f is 10 x its seq; the receiver holds packet k - 3 at its tick k and shows f + 0.5
    tx = rows(np.arange(100, 200), np.zeros(100), 10.0 * np.arange(100, 200), np.zeros(100))
    k = np.arange(50)
    held = k >= 3
    peer = np.where(held, 100 + k - 3, 0)
    rx = rows(1000 + k, peer, np.where(held, 10.0 * peer + 0.5, 7.0), held)
    r = causal_error(rx, tx, "f")
    assert r == {"ticks": 50, "held": 47, "matched": 47, "unmatched": 0, "max_abs": 0.5, "rms": 0.5, "mean": 0.5}


def test_packets_from_outside_the_senders_log_are_unmatched():
    tx = rows([5, 6, 7], [0, 0, 0], [1.0, 2.0, 4.0], [0, 0, 0])
    rx = rows([1, 2, 3, 4], [6, 7, 8, 9], [2.0, 3.0, 0.0, 0.0], [1, 1, 1, 1])  # 8, 9: the sender's log ended
    r = causal_error(rx, tx, "f")
    assert (r["held"], r["matched"], r["unmatched"]) == (4, 2, 2)
    assert r["max_abs"] == 1.0 and r["mean"] == -0.5 and r["rms"] == pytest.approx(np.sqrt(0.5))
    empty = causal_error(rx, rows([], [], [], []), "f")
    assert empty["matched"] == 0 and empty["unmatched"] == 4 and empty["rms"] is None


def test_held_rows_and_older_logs():
    assert list(held_rows(rows([1, 2], [0, 3], [0, 0], [0, 1]))) == [False, True]
    # logs without has_peer: a row holds a packet when its peer send stamp is set
    old = np.rec.fromarrays([np.array([0, 5], np.uint64)], names=["peer_send_ns"])
    assert list(held_rows(old)) == [False, True]
    # older files named the force F: either name finds it
    tx, rx = rows([1, 2], [0, 0], [1.0, 2.0], [0, 0], "F"), rows([9], [2], [2.5], [1], "F")
    assert causal_error(rx, tx, "f")["max_abs"] == 0.5 and causal_error(rx, tx, "F")["max_abs"] == 0.5
    with pytest.raises(ValueError, match=r"receiver state lacks fields \['xdot'\]"):
        causal_error(rx, tx, "xdot")
