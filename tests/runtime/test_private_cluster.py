"""The local cluster is private by default (issue 19, item 12): a cluster of worker processes speaks TLS with a
throw-away certificate, so another process of the machine that finds its port can neither connect in plain
TCP nor with a certificate of its own, and cannot run code in the workers; ``private=False`` is plain TCP,
and in-process workers are reached only through inproc://."""

import subprocess
import sys
import textwrap

import pytest
from distributed import Client
from btfdist.config import resolve
from btfdist.runtime.client import close_client, make_client

_INTRUDER = textwrap.dedent("""
    import sys
    from pathlib import Path
    from distributed import Client
    from distributed.security import Security

    address, marker = sys.argv[1], Path(sys.argv[2])
    tcp = "tcp://" + address.split("://", 1)[1]
    tries = [(tcp, None), (address, Security.temporary())]
    for target, security in tries:
        try:
            with Client(target, security=security, timeout="3s") as c:
                c.run(lambda: Path(str(marker)).write_text("ran in a worker"))
        except Exception as exc:
            print(f"refused {target}: {type(exc).__name__}", flush=True)
        else:
            print(f"CONNECTED {target}", flush=True)
""")


@pytest.mark.timeout(120)
def test_worker_processes_refuse_every_process_without_the_run_certificate(tmp_path):
    client = make_client(workers=1, threads_per_worker=1, dashboard=False, local_workers="processes")
    try:
        address = client.scheduler.address
        assert address.startswith("tls://127.0.0.1:"), address
        workers = list(client.scheduler_info(n_workers=-1)["workers"])
        assert workers and all(w.startswith("tls://") for w in workers), workers
        assert client.submit(sum, [1, 2]).result() == 3
        # Another process on the machine (a neighbour who found the port), plain TCP and its own certificate,
        # against the scheduler and the worker.
        marker = tmp_path / "intruded"
        for target in (address, workers[0]):
            r = subprocess.run([sys.executable, "-c", _INTRUDER, target, str(marker)], capture_output=True,
                               text=True, timeout=90)
            assert r.returncode == 0, r.stderr
            assert "CONNECTED" not in r.stdout and r.stdout.count("refused") == 2, r.stdout + r.stderr
        assert not marker.exists()
        # The run's own client still works after the refusals.
        assert client.submit(sum, [3, 4]).result() == 7
    finally:
        close_client(client)


def test_private_false_is_plain_tcp_that_any_client_reaches():
    client = make_client(workers=1, threads_per_worker=1, dashboard=False, local_workers="processes",
                         private=False)
    try:
        address = client.scheduler.address
        assert address.startswith("tcp://127.0.0.1:"), address
        with Client(address, timeout="10s") as other:
            assert other.submit(sum, [1, 2]).result() == 3
    finally:
        close_client(client)


def test_in_process_workers_are_reached_only_in_memory():
    client = make_client(workers=1, dashboard=False, local_workers="threads")
    try:
        listeners = [listener.contact_address for listener in client.cluster.scheduler.listeners]
        assert listeners and all(a.startswith("inproc://") for a in listeners), listeners
        workers = list(client.scheduler_info(n_workers=-1)["workers"])
        assert workers and all(w.startswith("inproc://") for w in workers), workers
    finally:
        close_client(client)


def test_private_is_on_by_default_and_can_be_turned_off(monkeypatch):
    assert resolve("cluster", {})["private"] is True
    monkeypatch.setenv("BTFDIST_CLUSTER__PRIVATE", "false")
    assert resolve("cluster", {})["private"] is False
    assert resolve("cluster", {"private": True})["private"] is True


def test_in_process_workers_on_every_interface_speak_tls():
    client = make_client(workers=1, dashboard=False, local_workers="threads", host="0.0.0.0")
    try:
        address = client.scheduler.address
        assert address.startswith("tls://"), address
        assert client.submit(sum, [1, 2]).result() == 3
    finally:
        close_client(client)
