"""Who may reach a local run: the Ray that evoctl starts itself listens on loopback only (GCS, raylet, the actor
workers, the dashboard and its agents, the runtime-env agent) and takes only this run's token.

`connect(cfg)` starts Ray as `evoctl train --workers N` does; one trivial actor makes a worker process listen. Every
listening TCP socket of this process and its descendants (Ray's processes are all forked from here) must be on
127.0.0.0/8 or ::1 (an IPv4-mapped ::ffff:127.x counts as loopback). The dashboard's job API refuses a request
without the run's token, and the token is in no file of the session's directory nor in ~/.ray/auth_token.
"""

from __future__ import annotations

import ipaddress
import os
import urllib.error
import urllib.request
from pathlib import Path

import psutil
import pytest
import ray

from evoctl.config import load_config
from evoctl.service import driver

TINY = Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml"

pytestmark = pytest.mark.timeout(120)


def listening_sockets() -> list[tuple[str, int, str, int]]:
    """(address, port, process name, pid) of every TCP socket in LISTEN of this process and its descendants."""
    me = psutil.Process()
    out = []
    for proc in [me, *me.children(recursive=True)]:
        try:
            conns = proc.net_connections(kind="tcp")
            name = proc.name()
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
        out += [(c.laddr.ip, c.laddr.port, name, proc.pid) for c in conns if c.status == psutil.CONN_LISTEN]
    return out


def is_loopback(host: str) -> bool:
    ip = ipaddress.ip_address(host.split("%")[0])
    mapped = getattr(ip, "ipv4_mapped", None)
    return (mapped or ip).is_loopback


def off_loopback(sockets):
    return sorted(s for s in sockets if not is_loopback(s[0]))


@ray.remote(num_cpus=0)
class Probe:
    def ping(self) -> int:
        return os.getpid()


@pytest.fixture
def local_ray(monkeypatch):
    for name in ("RAY_ADDRESS", "RAY_AUTH_TOKEN", "RAY_AUTH_MODE", "RAY_AUTH_TOKEN_PATH"):
        monkeypatch.delenv(name, raising=False)
    if ray.is_initialized():
        ray.shutdown()
    cfg = load_config(TINY)
    assert driver.connect(cfg) is True
    try:
        yield cfg
    finally:
        driver.disconnect()
    assert "RAY_AUTH_TOKEN" not in os.environ


def http_status(url: str, token: str | None = None) -> int:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=10) as reply:
            return reply.status
    except urllib.error.HTTPError as err:
        return err.code


def test_local_ray_listens_on_loopback_only(local_ray):
    probe = Probe.remote()
    worker_pid = ray.get(probe.ping.remote(), timeout=60)
    sockets = listening_sockets()
    names = {name for *_, name, _ in sockets}
    # the processes the check is about are there to be checked
    assert any("gcs_server" in n for n in names) and any("raylet" in n for n in names), sorted(names)
    assert any(pid == worker_pid for *_, pid in sockets), (worker_pid, sockets)
    assert off_loopback(sockets) == [], "\n".join(map(str, off_loopback(sockets)))


def test_local_ray_takes_only_this_runs_token(local_ray):
    token = os.environ.get("RAY_AUTH_TOKEN")
    assert os.environ.get("RAY_AUTH_MODE") == "token" and token and len(token) >= 32
    node = ray._private.worker._global_node
    assert node.webui_url, "no dashboard to ask"
    jobs = f"http://{node.webui_url}/api/jobs/"  # the job API: a job is code to run
    assert http_status(jobs) in (401, 403)
    assert http_status(jobs, "not-" + token) in (401, 403)
    assert http_status(jobs, token) == 200
    default_token = Path.home() / ".ray" / "auth_token"
    assert not default_token.exists() or token not in default_token.read_text()
    session = Path(node.get_session_dir_path())
    for path in session.rglob("*"):
        if path.is_file() and not path.is_symlink() and path.stat().st_size < 50_000_000:
            assert token.encode() not in path.read_bytes(), path
