"""Two hosts, as a user would run them: master and slave in two network namespaces joined by a
veth pair that this test creates (addresses that exist only inside them), the middleman and an
observer beside the slave. Processes started by hand with the shared run id and token file."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest
from helpers import ROOT, SCENARIOS, run_summary

pytestmark = pytest.mark.slow

NET = "10.251.0"  # exists only inside the two namespaces below, on their veth pair
PORT = 17447


def sh(*cmd: str) -> None:
    subprocess.run(cmd, check=True, capture_output=True, timeout=20)


@pytest.fixture
def two_hosts():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2 (`ip`)")
    tag = str(os.getpid() % 100000)
    a, b = f"tta{tag}", f"ttb{tag}"
    va, vb = f"tva{tag}", f"tvb{tag}"
    try:
        sh("ip", "netns", "add", a)
        sh("ip", "netns", "add", b)
    except (subprocess.CalledProcessError, OSError) as e:
        for ns in (a, b):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        pytest.skip(f"cannot create network namespaces here: {e}")
    try:
        sh("ip", "link", "add", va, "type", "veth", "peer", "name", vb)
        sh("ip", "link", "set", va, "netns", a)
        sh("ip", "link", "set", vb, "netns", b)
        for ns, dev, host in ((a, va, 1), (b, vb, 2)):
            sh("ip", "-n", ns, "addr", "add", f"{NET}.{host}/30", "dev", dev)
            sh("ip", "-n", ns, "link", "set", dev, "up")
            sh("ip", "-n", ns, "link", "set", "lo", "up")
        yield a, b
    finally:
        for ns in (a, b):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=20)


def test_master_and_slave_on_two_hosts(two_hosts, tmp_path):
    ns_a, ns_b = two_hosts
    scen = str(SCENARIOS / "demo.toml")
    tok = tmp_path / "token"
    tok.write_text("two-host-secret")
    ep = f"tcp/{NET}.2:{PORT}"
    common = ["--run-id", "twohosts", "--token-file", str(tok), "--duration", "2"]
    out = tmp_path / "summary.json"
    py = sys.executable

    def start(ns: str, *argv: str) -> subprocess.Popen[bytes]:
        return subprocess.Popen(["ip", "netns", "exec", ns, py, "-m", *argv], cwd=ROOT,
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE)

    procs = [
        start(ns_b, "netem", scen, "--listen", ep, "--observers", "1", *common),
        start(ns_b, "teleop.cli", "watch", scen, "--connect", ep, "--summary-json", str(out),
              "--quiet", *common),
        start(ns_b, "slave_site", scen, "--connect", ep, *common),
        start(ns_a, "master_site", scen, "--connect", ep, *common),
    ]
    try:
        rc = procs[1].wait(180)
        errs = [p.stderr.read().decode(errors="replace")[-1500:] if p.poll() is not None
                else "" for p in procs]
        assert rc == 0, errs
        for p in procs:
            p.wait(30)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(10)
    s = json.loads(out.read_text())
    assert s["complete"] and s["ticks"] == 2000
    # the slave measured its clock offset to the middleman on its host, the master across
    # the veth: both tiny (one kernel), but measured
    # lockstep is deterministic whatever carries the bytes: same digest as on loopback
    ref = run_summary(tmp_path, scen, "--duration", "2", name="loopback")
    assert s["trajectory_digest"] == ref["trajectory_digest"]
