"""TLS end to end on real processes: certificates made by deploy/make-certs.sh, a `dask scheduler` and `dask
worker` processes that speak only TLS, and a compress through jobs/compress.py with configs/tls.yaml (its TLS
files and scheduler file pointed at this test's by BTFDIST_* variables); a LocalCluster started over TLS from the
same settings."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import xarray as xr

from btfdist.errors import ClusterError
from btfdist.runtime.client import make_client, security_from
from _helpers import Cluster, assert_one_error_line, env_with, synth

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tls")
    r = subprocess.run(["bash", str(ROOT / "deploy" / "make-certs.sh"), str(folder), "localhost", "127.0.0.1"],
                       capture_output=True, text=True)
    if r.returncode != 0 and "openssl" in r.stderr:
        pytest.skip("needs the openssl command")
    assert r.returncode == 0, r.stderr
    return {name: folder / f"{name}.pem" for name in ("ca", "cert", "key")}


def _tls_args(certs):
    return ["--tls-ca-file", str(certs["ca"]), "--tls-cert", str(certs["cert"]), "--tls-key", str(certs["key"])]


@pytest.mark.timeout(300)
def test_compress_over_tls_with_real_processes(tmp_path, certs):
    client, workers, logs = tmp_path / "client", tmp_path / "workers", tmp_path / "tmp"
    for d in (client, logs):
        d.mkdir()
    security = security_from(str(certs["ca"]), str(certs["cert"]), str(certs["key"]))
    cluster = Cluster(tmp_path, workers, scheduler_args=["--protocol", "tls", *_tls_args(certs)],
                      worker_args=_tls_args(certs), security=security)
    try:
        address = json.loads(cluster.file.read_text())["address"]
        assert address.startswith("tls://127.0.0.1:")
        raw = synth(client / "raw.zarr")
        env = env_with(logs, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]), BTFDIST_CLUSTER__SCHEDULER_FILE=str(cluster.file),
                       BTFDIST_CLUSTER__TLS_CA_FILE=str(certs["ca"]), BTFDIST_CLUSTER__TLS_CERT=str(certs["cert"]),
                       BTFDIST_CLUSTER__TLS_KEY=str(certs["key"]))
        r = subprocess.run([sys.executable, str(ROOT / "jobs" / "compress.py"), str(ROOT / "configs" / "tls.yaml"),
                            str(raw), str(client / "out.zarr"), "-k", "3"], capture_output=True, text=True, env=env,
                           timeout=240)
        assert r.returncode == 0, r.stderr
        assert xr.open_zarr(client / "out.zarr", consolidated=False)["S"].size == 3
        # The same scheduler refuses a client without the certificate: one line, nothing written.
        no_cert = {k: v for k, v in env.items() if not k.startswith("BTFDIST_CLUSTER__TLS")}
        r = subprocess.run([sys.executable, str(ROOT / "jobs" / "compress.py"), str(ROOT / "configs" / "tls.yaml"),
                            str(raw), str(client / "other.zarr"), "-k", "3"], capture_output=True, text=True,
                           env={**no_cert, "HOME": str(tmp_path)}, timeout=120)
        assert r.returncode == 1
        assert_one_error_line(r.stderr, r"cluster.tls-ca-file: .*ca.pem does not exist")
    finally:
        cluster.close()


def test_a_local_cluster_speaks_tls_from_the_settings(certs):
    c = make_client(workers=1, threads_per_worker=1, dashboard=False, tls_ca_file=str(certs["ca"]),
                    tls_cert=str(certs["cert"]), tls_key=str(certs["key"]))
    try:
        assert c.scheduler.address.startswith("tls://127.0.0.1:")
        assert all(w.startswith("tls://") for w in c.scheduler_info(n_workers=-1)["workers"])
        assert c.submit(sum, [1, 2]).result() == 3
    finally:
        cluster = c.cluster
        c.close()
        cluster.close()


def test_partial_tls_settings_are_one_clear_error(certs):
    with pytest.raises(ClusterError, match=r"TLS needs cluster.tls-ca-file, cluster.tls-cert and cluster.tls-key; "
                                           r"cluster.tls-key not given"):
        security_from(str(certs["ca"]), str(certs["cert"]), None)
