"""``tracker status`` in its own process against a running daemon (the in-process service on the
simulated devices, zenoh on a free port), against no daemon, and against answers that are not a
healthy daemon's (a zenoh router of the test answering garbage, a stale and a starting status)."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import zenoh
from faults_support import sim_config, started, stop

from tracker.bench.daemon import free_port
from tracker.commands.status import EX_UNAVAILABLE, same_host
from tracker.payloads import Status, encode_status
from tracker.service import Service


def _status_cli(*args: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tracker", "status", *args], capture_output=True, text=True,
                          timeout=timeout_s)


def test_status_of_a_running_daemon_from_another_process(tmp_path):
    cfg = sim_config(tmp_path)
    svc = Service(cfg)
    endpoint = cfg.zenoh.listen[0]

    async def main():
        task = await started(svc)
        await asyncio.sleep(1.5)  # a status of the streaming daemon (it refreshes it every second)
        as_json, as_text, other = await asyncio.gather(  # three clients at once
            asyncio.to_thread(_status_cli, "--connect", endpoint, "--json"),
            asyncio.to_thread(_status_cli, "demo", "--connect", endpoint),
            asyncio.to_thread(_status_cli, "nobody", "--connect", endpoint, "--timeout", "0.5"),
        )
        return await stop(svc, task), as_json, as_text, other

    rc, as_json, as_text, other = asyncio.run(main())
    assert rc == 0
    assert as_json.returncode == 0, as_json.stderr
    (line,) = as_json.stdout.splitlines()
    d = json.loads(line)
    assert d["key"] == "wearable/demo/status" and d["subject"] == "demo" and d["state"] == "streaming"
    assert d["devices"]["xm"] == "streaming" and d["devices"]["coil"] == "armed"
    assert d["devices"]["mtx-00300100"] == d["devices"]["mtx-00300101"] == "streaming"
    assert d["counters"]["samples"] > 100 and d["counters"]["pipeline_errors"] == 0
    assert 0.0 <= d["age_s"] < 2.5 and d["problems"] == []
    assert as_text.returncode == 0, as_text.stderr
    assert as_text.stdout.startswith("wearable/demo/status: streaming (sample ")
    assert "xm streaming" in as_text.stdout and "PROBLEM" not in as_text.stdout
    # a subject no daemon has: nobody answers
    assert other.returncode == EX_UNAVAILABLE
    assert "no daemon answered wearable/nobody/status" in other.stderr


def test_no_router_is_unavailable_at_once():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    r = _status_cli("--connect", endpoint)
    assert r.returncode == EX_UNAVAILABLE
    assert f"cannot reach zenoh at {endpoint} (client mode)" in r.stderr and "Traceback" not in r.stderr
    assert time.monotonic() - t0 < 20.0  # not the 2 s query timeout after a connect that never comes


def _router(endpoint: str) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("listen/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    return zenoh.open(c)


def test_unhealthy_answers_fail_and_say_why_and_the_healthy_ones_still_print():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    healthy = Status(subject="ok", state="streaming", index=1200, time_s=10.0, devices={"xm": "streaming"},
                     host_time_ns=0)
    def now(**changes) -> bytes:
        return encode_status(dataclasses.replace(healthy, host_time_ns=time.monotonic_ns(), **changes))

    answers = {
        "wearable/ok/status": lambda: now(),
        "wearable/old/status": lambda: encode_status(dataclasses.replace(
            healthy, subject="old", host_time_ns=time.monotonic_ns() - 10_000_000_000)),
        "wearable/new/status": lambda: now(subject="new", state="starting"),
        "wearable/bad/status": lambda: b'{"v": 1, "type": "status", "subject": 3}\xff',
    }
    with _router(endpoint) as session:
        queryables = [
            session.declare_queryable(key, lambda q, key=key, make=make: q.reply(key, make()))
            for key, make in answers.items()
        ]
        with ThreadPoolExecutor(3) as pool:  # three clients at once
            everyone, one, text = pool.map(lambda a: _status_cli(*a, "--connect", endpoint),
                                           (("--json",), ("ok",), ("old",)))
        for q in queryables:
            q.undeclare()
    assert everyone.returncode == 1
    assert "Traceback" not in everyone.stderr
    assert "wearable/bad/status: the answer is not a status (" in everyone.stderr
    got = {d["key"]: d for d in map(json.loads, everyone.stdout.splitlines())}
    assert set(got) == {"wearable/ok/status", "wearable/old/status", "wearable/new/status"}
    assert got["wearable/ok/status"]["problems"] == []
    (stale,) = got["wearable/old/status"]["problems"]
    assert stale.startswith("stale: the daemon last updated its status 10.")
    assert got["wearable/new/status"]["problems"] == ["state starting"]
    assert one.returncode == 0 and one.stdout.startswith("wearable/ok/status: streaming"), one.stderr
    assert text.returncode == 1 and "  PROBLEM    stale: " in text.stdout


def test_the_status_age_is_only_judged_on_this_host():
    assert same_host(["tcp/127.0.0.1:7447", "tcp/localhost:7447", "tcp/[::1]:7447", "unixsock-stream//tmp/z"])
    assert same_host(["tls/127.0.0.1:7447#iface=lo"])
    assert not same_host(["tcp/127.0.0.1:7447", "tls/192.168.4.2:7447"])
    assert not same_host(["tcp/tracker.local:7447"])
