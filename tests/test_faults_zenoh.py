"""zenoh: subscribers that are slow or vanish never stall the daemon's pipeline; the daemon takes no
commands from the network (puts into its keys change nothing, its queryables only read); and the
shipped router configuration (config/zenoh-secure-example.json5: authentication + access control)
refuses a session without the rights. Real sessions in separate processes."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from faults_support import Timed, sim_config, started, stop

from tracker.bench.daemon import free_port
from tracker.service import Service

SECURE_EXAMPLE = Path(__file__).resolve().parents[1] / "config" / "zenoh-secure-example.json5"

SUBSCRIBER = textwrap.dedent("""
    import sys, time, zenoh
    from tracker.client import session_config
    endpoint, delay = sys.argv[1], float(sys.argv[2])
    s = zenoh.open(session_config(connect=(endpoint,), mode="peer"))
    def slow(sample):
        time.sleep(delay)  # a subscriber that cannot keep up: its callback holds zenoh's thread
    sub = s.declare_subscriber("wearable/**", slow)
    print("ready", flush=True)
    sys.stdin.read()
""")


def _subscriber(endpoint: str, delay_s: float) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, endpoint, str(delay_s)],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    return p


def test_slow_and_vanishing_subscribers_never_stall_the_pipeline(tmp_path):
    cfg = sim_config(tmp_path)
    endpoint = cfg.zenoh.listen[0]
    out = Timed()
    svc = Service(cfg, on_pose=out)
    subs = []

    async def main():
        task = await started(svc)
        # started off the loop (a blocked loop would make the in-process simulated XM catch up in a burst)
        subs.append(await asyncio.to_thread(_subscriber, endpoint, 0.05))  # 20 samples/s of ~240: behind
        subs.append(await asyncio.to_thread(_subscriber, endpoint, 0.0))
        n0, t0 = len(out.poses), time.monotonic()
        await asyncio.sleep(1.5)
        subs[1].send_signal(signal.SIGKILL)  # vanishes without closing its session
        await asyncio.sleep(4.0)
        return await stop(svc, task), n0, t0

    try:
        rc, n0, t0 = asyncio.run(main())
    finally:
        for p in subs:
            p.kill()
            p.wait(timeout=10)
    assert rc == 0
    times = np.array(out.times[n0:])
    poses = out.poses[n0:]
    expected = (times[-1] - t0) * 120.0  # one segment: one pose per sample
    assert len(poses) > 0.9 * expected, (len(poses), expected)
    gaps = np.diff(times)
    worst = int(np.argmax(gaps))
    # never held up: a put blocked behind the slow subscriber's queue would show as throughput (above)
    # and one blocked behind the killed subscriber's link until its lease ends (10 s) as a gap of
    # seconds. Not tighter: with two CPU hogs on this 2-core machine the loop alone paused 0.32 s once.
    assert gaps[worst] < 1.0, (gaps[worst], times[worst] - t0)
    assert np.all(np.diff([p.index for p in poses]) == 1)  # no sample lost in the pipeline
    assert svc.publisher is None and svc.counters.pipeline_errors == 0


def test_the_last_status_is_put_a_grace_before_the_liveliness_tokens_go(tmp_path):
    """zenoh sends a token's withdrawal at Control priority, ahead of a Data put still queued: the
    stop leaves FINAL_STATUS_GRACE_S between its last status and closing the session (the e2e test
    saw the delete 87 us before the last status once, on a loaded machine)."""
    from tracker.service import FINAL_STATUS_GRACE_S

    svc = Service(sim_config(tmp_path))
    events: list[tuple[str, float, str]] = []

    async def main():
        task = await started(svc)
        pub = svc.publisher
        put, close = pub.publish_status, pub.close
        pub.publish_status = lambda st: events.append(("status", time.monotonic(), st.state)) or put(st)
        pub.close = lambda: events.append(("close", time.monotonic(), "")) or close()
        return await stop(svc, task)

    assert asyncio.run(main()) == 0
    last = max(t for kind, t, state in events if kind == "status")
    assert [state for kind, _, state in events if kind == "status"][-1] == "stopping"
    closes = [t for kind, t, _ in events if kind == "close"]
    assert len(closes) == 1 and closes[0] - last >= FINAL_STATUS_GRACE_S


def test_puts_and_queries_into_the_daemons_keys_change_nothing(tmp_path):
    """The daemon declares no subscriber: a put anywhere under its prefix has no effect; its queryables
    answer the same with or without a payload."""
    cfg = sim_config(tmp_path)
    svc = Service(cfg)

    def client() -> tuple:
        """The other application, on its own thread: zenoh's calls block, and on the daemon's loop they
        held up the in-process simulated XM (on a busy machine past its 1 s MTData watchdog)."""
        s = zenoh.open(_client(cfg.zenoh.listen[0], mode="peer"))
        try:
            before_cfg = _get(s, "wearable/demo/config")
            before_state = json.loads(_get(s, "wearable/demo/status"))["state"]
            for key in ("wearable/demo/config", "wearable/demo/status", "wearable/demo/upper_arm/pose",
                        "wearable/demo/recording", "wearable/demo/coil/current_a", "wearable/demo/stop"):
                s.put(key, json.dumps({"enabled": True, "current_a": [9, 9, 9], "recording": True}))
                s.delete(key)
            replies = [r.ok.payload.to_bytes() for r in s.get("wearable/demo/config", payload=b'{"zenoh":{}}',
                                                             timeout=2.0) if r.ok]
            time.sleep(1.5)
            after_cfg = _get(s, "wearable/demo/config")
            after_state = json.loads(_get(s, "wearable/demo/status"))["state"]
        finally:
            s.close()
        return before_cfg, after_cfg, before_state, after_state, replies

    async def main():
        task = await started(svc)
        await asyncio.sleep(1.2)  # the status queryable answers the last 1 Hz status
        seen = await asyncio.to_thread(client)
        return (await stop(svc, task), *seen)

    cfg0 = svc.cfg
    rc, before_cfg, after_cfg, before_state, after_state, replies = asyncio.run(main())
    assert rc == 0
    assert before_cfg == after_cfg == replies[0].decode()
    assert before_state == after_state == "streaming"
    assert svc.cfg is cfg0 and svc.recorder is None  # nothing reconfigured, no recording started
    assert svc.counters.pipeline_errors == 0 and svc.counters.faults == 0


def _get(session, key: str) -> str:
    for r in session.get(key, timeout=2.0):
        if r.ok:
            return r.ok.payload.to_bytes().decode()
    raise AssertionError(f"no reply on {key}")


def _client(endpoint: str, user: str | None = None, password: str | None = None, mode: str = "client"):
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    if user is not None:
        c.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        c.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return c


ROUTER = textwrap.dedent("""
    import json, sys, zenoh
    path, endpoint, users = sys.argv[1:4]
    c = zenoh.Config.from_file(path)  # the shipped example, with a loopback endpoint and test paths
    c.insert_json5("listen/endpoints", json.dumps([endpoint]))
    c.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(users))
    s = zenoh.open(c)
    print("ready", flush=True)
    sys.stdin.read()
    s.close()
""")


@pytest.fixture(scope="module")
def secure_router(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("acl")
    users = tmp / "users.txt"
    users.write_text("tracker:tracker-secret\nviewer:viewer-secret\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.Popen([sys.executable, "-c", ROUTER, str(SECURE_EXAMPLE), endpoint, str(users)],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline().strip()
    if line != "ready":
        p.kill()
        raise AssertionError(f"router did not start: {p.stderr.read()[-2000:]}")
    yield endpoint
    p.stdin.close()
    p.wait(timeout=10)


@pytest.mark.parametrize("creds", [None, ("viewer", "wrong"), ("intruder", "x")])
def test_a_session_without_the_rights_is_refused_by_the_router(secure_router, creds):
    user, password = creds if creds else (None, None)
    with pytest.raises(zenoh.ZError):
        zenoh.open(_client(secure_router, user, password))


def test_access_control_lets_poses_out_and_no_command_in(secure_router):
    daemon = zenoh.open(_client(secure_router, "tracker", "tracker-secret"))
    app = zenoh.open(_client(secure_router, "viewer", "viewer-secret"))
    watcher = zenoh.open(_client(secure_router, "viewer", "viewer-secret"))
    got: list[str] = []
    try:
        sub = watcher.declare_subscriber("wearable/**", lambda s: got.append(str(s.key_expr)))
        q = daemon.declare_queryable("wearable/demo/status", lambda query: query.reply(query.key_expr, b"{}"))
        time.sleep(0.5)
        for _ in range(5):
            daemon.put("wearable/demo/upper_arm/pose", b"{}")
            app.put("wearable/demo/config", b'{"recording": true}')  # an application trying to command
            app.put("wearable/demo/upper_arm/pose", b"{}")  # or to forge a pose
        replies = [r.ok.payload.to_bytes() for r in app.get("wearable/demo/status", timeout=2.0) if r.ok]
        deadline = time.monotonic() + 2.0
        while len(got) < 5 and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.3)
        sub.undeclare()
        q.undeclare()
    finally:
        for s in (daemon, app, watcher):
            s.close()
    assert got == ["wearable/demo/upper_arm/pose"] * 5  # the daemon's poses only, none of the app's puts
    assert replies == [b"{}"]  # applications may query the daemon's status
