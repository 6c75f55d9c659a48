"""Metrics on logged state rows (``/master/state``, ``/slave/state`` read back from MCAP): the causal
alignment of :mod:`common.science.metrics` (each tick against the peer tick that sent the packet it
holds, by sequence number) done on the logs, for ``teleop log metrics``, the online experiment and the
tests. Field names older files used are accepted (``logschema.LEGACY``)."""

from __future__ import annotations

import numpy as np

from common.io import logschema


def held_rows(arr: np.ndarray) -> np.ndarray:
    """The rows that held a peer packet this tick.

    Parameters
    ----------
    arr : ndarray
        State rows (``has_peer``, or in older logs ``peer_send_ns``).

    Returns
    -------
    ndarray of bool
    """
    names = arr.dtype.names
    if "has_peer" in names:
        return arr["has_peer"].astype(bool)
    return arr["peer_send_ns"] > 0


def causal_error(rx: np.ndarray, tx: np.ndarray, field: str) -> dict:
    """For each receiver tick holding a packet from the sender: ``rx[field] - tx[field]`` at the tick that
    sent it.

    The logs' form of the simulator's causal alignment (module docstring): ``teleop log metrics``, the
    online experiment and the tests use it on MCAP state rows.

    Parameters
    ----------
    rx, tx : ndarray
        The receiver's and the sender's state rows (fields ``seq``, ``peer_seq`` and ``field``).
    field : str
        The quantity compared (today's or a legacy name), e.g. ``f`` (N), ``xdot`` (m/s), ``x`` (m).

    Returns
    -------
    dict
        ``ticks``, ``held``, ``matched``, ``unmatched`` (held packets the sender's log does not hold),
        and ``max_abs``, ``rms``, ``mean`` of the error in the field's unit (None without matches). With several
        axes these are of the error's Euclidean norm, and ``axes`` holds each axis' ``max_abs``, ``rms`` and
        ``mean`` as lists.

    Raises
    ------
    ValueError
        A log lacks one of the fields.
    """
    both = set(rx.dtype.fields or ()) & set(tx.dtype.fields or ())
    old = {new: o for o, new in logschema.LEGACY.items()}
    field = next((c for c in (field, logschema.LEGACY.get(field), old.get(field)) if c in both), field)
    for a, n in ((rx, "receiver"), (tx, "sender")):
        missing = {"seq", "peer_seq", field} - set(a.dtype.fields or ())
        if missing:
            raise ValueError(f"{n} state lacks fields {sorted(missing)}")
    held = held_rows(rx)
    seqs = tx["seq"].astype(np.uint64)
    order = np.argsort(seqs, kind="stable")
    sorted_seqs = seqs[order]
    want = rx["peer_seq"][held].astype(np.uint64)
    pos = np.searchsorted(sorted_seqs, want)
    pos_c = np.minimum(pos, len(sorted_seqs) - 1) if len(sorted_seqs) else pos
    found = (pos < len(sorted_seqs)) & (sorted_seqs[pos_c] == want) if len(sorted_seqs) else np.zeros(0, bool)
    rx_vals = rx[field][held][found].astype(float)
    tx_vals = tx[field][order[pos_c[found]]].astype(float) if len(sorted_seqs) else np.zeros(0)
    err = rx_vals - tx_vals
    out = {"ticks": int(len(rx)), "held": int(held.sum()), "matched": int(found.sum()),
           "unmatched": int(held.sum() - found.sum())}
    if len(err) and err.ndim == 2:
        # several axes: the error is a vector; the headline figures are of its Euclidean norm, and each axis
        # is reported too (``axes``)
        norm = np.linalg.norm(err, axis=1)
        out.update(max_abs=float(np.max(norm)), rms=float(np.sqrt(np.mean(norm ** 2))), mean=float(np.mean(norm)),
                   axes={"max_abs": np.max(np.abs(err), axis=0).tolist(),
                         "rms": np.sqrt(np.mean(err ** 2, axis=0)).tolist(), "mean": np.mean(err, axis=0).tolist()})
    elif len(err):
        out.update(max_abs=float(np.max(np.abs(err))), rms=float(np.sqrt(np.mean(err ** 2))),
                   mean=float(np.mean(err)))
    else:
        out.update(max_abs=None, rms=None, mean=None)
    return out
