"""What moved between workers during a run: bytes by task prefix, from the workers' transfer logs.

Each worker logs every transfer of task results it fetched from another worker (distributed's
``Worker.transfer_incoming_log``: the keys and their sizes as :func:`dask.sizeof.sizeof` measures them;
btfdist registers the true size of an :class:`~btfdist.linalg.Eigenspace`). Grouped by the key's prefix, this
is the transfer volume of each level of the merge tree (the inputs of level one are ``empca-block`` results,
of level two ``merge-one`` results, ...), of the basis sent to the projection tasks (``merged-basis``) and of
any block that had to move (``read-block``: a kept block projected elsewhere than where it was read).
"""

from __future__ import annotations

from dask.utils import key_split

__all__ = ["clear_transfers", "transfers_by_prefix"]


def _incoming(dask_worker=None, clear=False):
    log = [{"keys": {str(k): int(v) for k, v in entry["keys"].items()}, "who": str(entry["who"]),
            "duration": float(entry["duration"])} for entry in dask_worker.transfer_incoming_log]
    if clear:
        dask_worker.transfer_incoming_log.clear()
    return log


def clear_transfers(client) -> None:
    """Forget every worker's transfer log (before the run to be measured).

    Parameters
    ----------
    client : distributed.Client
    """
    client.run(_incoming, clear=True)


def transfers_by_prefix(client, *, clear: bool = False) -> dict:
    """Bytes and keys fetched between workers, by task prefix, since the logs were last cleared.

    Parameters
    ----------
    client : distributed.Client
    clear : bool, default False
        Clear the logs after reading them.

    Returns
    -------
    dict
        ``{prefix: {"bytes": int, "keys": int, "seconds": float}}`` (seconds: the transfers' summed
        durations, each shared among the keys it carried by size), sorted by prefix.
    """
    out: dict = {}
    for log in client.run(_incoming, clear=clear).values():
        for entry in log:
            total = sum(entry["keys"].values()) or 1
            for key, nbytes in entry["keys"].items():
                row = out.setdefault(key_split(key), {"bytes": 0, "keys": 0, "seconds": 0.0})
                row["bytes"] += nbytes
                row["keys"] += 1
                row["seconds"] += entry["duration"] * nbytes / total
    return dict(sorted(out.items()))
