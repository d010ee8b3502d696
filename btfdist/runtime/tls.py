"""TLS for a run's client and the clusters it starts: distributed's security settings from the config's
certificate files (:func:`security_from`), and the check that a ``tls://`` scheduler gets one."""

from __future__ import annotations
from pathlib import Path
from ..errors import ClusterError


def security_from(tls_ca_file: str | None = None, tls_cert: str | None = None, tls_key: str | None = None):
    """distributed's :class:`~distributed.security.Security` from the config's TLS files, or None.

    The one certificate and key serve every role this process plays: the client, and the scheduler and
    workers of a cluster it starts.

    Parameters
    ----------
    tls_ca_file : str, optional
        CA certificate file.
    tls_cert : str, optional
        Certificate file.
    tls_key : str, optional
        Private key file.

    Returns
    -------
    distributed.security.Security or None
        Requiring encryption; None when no file is given (then distributed's own ``distributed.comm.tls.*``
        settings apply).

    Raises
    ------
    ClusterError
        Only some of the three files are given, or one does not exist.
    """
    files = {"tls-ca-file": tls_ca_file, "tls-cert": tls_cert, "tls-key": tls_key}
    if not any(files.values()):
        return None
    missing = [key for key, value in files.items() if not value]
    if missing:
        raise ClusterError(f"TLS needs cluster.tls-ca-file, cluster.tls-cert and cluster.tls-key; "
                           f"{', '.join('cluster.' + m for m in missing)} not given")
    for key, value in files.items():
        if not Path(value).expanduser().is_file():
            raise ClusterError(f"cluster.{key}: {value} does not exist")
    from distributed.security import Security

    ca, cert, key = (str(Path(v).expanduser()) for v in files.values())
    return Security(tls_ca_file=ca, tls_client_cert=cert, tls_client_key=key, tls_scheduler_cert=cert,
                    tls_scheduler_key=key, tls_worker_cert=cert, tls_worker_key=key, require_encryption=True)


def _check_security(address: str | None, security=None) -> None:
    """A ``tls://`` address needs TLS settings in the Dask config, or distributed fails with a TypeError."""
    if not address or not address.startswith("tls://") or security is not None:
        return
    from distributed.security import Security

    if Security().get_connection_args("client")["ssl_context"] is None:
        raise ClusterError(
            f"the scheduler at {address} speaks TLS, but no TLS security configuration was found: set "
            "distributed.comm.tls.ca-file, distributed.comm.tls.client.cert and distributed.comm.tls.client.key "
            "in the Dask config (e.g. DASK_DISTRIBUTED__COMM__TLS__CA_FILE=ca.pem, ...)"
        )


def private_security():
    """A throw-away TLS identity for one local cluster: only the processes that hold it can connect.

    distributed's :meth:`~distributed.security.Security.temporary` makes a self-signed certificate and its
    key in memory; the scheduler, the workers (the key reaches the worker processes through their start-up
    pipe, never a file) and this client present it, and every connection must (mutual TLS,
    ``require_encryption``). Another user's process on the machine can reach the ports but cannot complete
    a handshake, so it cannot run code in the workers (``client.run``).

    Returns
    -------
    distributed.security.Security

    Raises
    ------
    ClusterError
        The ``cryptography`` package is missing (it is a dependency of btfdist; ``cluster.private: false``
        runs without it).
    """
    from distributed.security import Security

    try:
        return Security.temporary()
    except ImportError:
        raise ClusterError("a private local cluster (cluster.private, the default) needs the cryptography "
                           "package: pip install cryptography, or set cluster.private: false") from None
