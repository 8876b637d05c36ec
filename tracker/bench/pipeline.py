"""Per-sample cost of the pipeline, from the devices' bytes to a pose on zenoh, split by stage.

Input: a simulated run (tracker.simulation.generate of ``arm_walking``, seed 0: 26 s, one remote MTx)
turned into the byte records the devices would send (tracker.evaluation.table.records_of), i.e. what
the daemon's taps hand to the decoder. Each method (``paper``, ``tight`` and ``tight-walk`` of
tracker.pipeline) runs the whole recording ``repeats`` times; the figures are medians.

Normalisation: microseconds per IMU sample per remote sensor (the cost grows with the remote MTx; the
source MTx's orientation and the decoding are shared, so with one remote sensor the figure is the cost
of one whole sample). ``pipeline_us_per_sample`` = decode + pipeline + publish of the default method.

Split (a second, instrumented pass; the sum exceeds the plain total by the timers' own cost, about
0.3 us per timed call): ``decode`` (InputDecoder: frames -> BusSample / coil events), ``orientation``
(VQF of every MTx), ``predict`` (the filter's per-sample prediction), ``update`` (everything a finished
pulse cycle costs: the 6-DOF solve, the per-pulse or loose update, the re-propagation to now),
``demod`` (the pulse demodulator), ``pose`` (the Pose record), ``other`` (the rest of the pipeline:
lag compensation, logs, snapshots), ``publish`` (tracker.payloads JSON encoding + zenoh ``put`` on a
real session with a subscriber in the same process, connected over loopback TCP).
Only the outermost timed call counts: a predict inside a fix's re-propagation is the fix's cost.
"""

from __future__ import annotations

import functools
import inspect
import statistics
import time
from collections.abc import Callable
from dataclasses import replace

NAME = "pipeline"
DESCRIPTION = "pipeline per IMU sample per remote sensor (decode, orientation, predict, update, publish)"
SCENARIO = "arm_walking"
METHODS_MEASURED = ("paper", "tight", "tight-walk", "tight-walk-tilt", "tight-early", "tight-still")
STAGES = ("decode", "orientation", "predict", "update", "demod", "pose", "other", "publish")


def simulated_records(scenario: str = SCENARIO, seed: int = 0):
    """(records, dids, names, options_base): the byte records of a simulated run, and the pipeline's
    option adjustments a user would configure for it (mounting offset, hemisphere, noise profile)."""
    import numpy as np

    from tracker.evaluation.table import records_of
    from tracker.simulation.generate import generate

    res = generate(scenario, seed=seed, profile="paper", keep_internal=False)
    names = res.imu_names
    q0 = res.relative_position_source_m(names[1])[0]
    return records_of(res), tuple(res.dids), tuple(names), {
        "source_imu_offset_m": tuple(float(v) for v in res.scenario.source.imu_offset_m),
        "hemisphere": tuple(float(v) for v in q0 / np.linalg.norm(q0)),
    }


def make_pipeline(method: str, dids, names, hints):
    from tracker.pipeline import Pipeline, method_options
    from tracker.replay import options_for_profile

    o = options_for_profile(method_options(method), "paper")
    o = replace(o, source_imu_offset_m=hints["source_imu_offset_m"],
                magnetic=replace(o.magnetic, hemisphere=hints["hemisphere"]))
    segments = {did: n for did, n in zip(dids, names, strict=True) if n != names[0]}
    return Pipeline(dids[0], segments, o)


class _StageTimer:
    """Patches methods so that each outermost call adds its wall time to a stage (restored on exit)."""

    def __init__(self, targets: dict[str, list[tuple[type, str]]]):
        self.targets = targets
        self.totals = dict.fromkeys(targets, 0.0)
        self._depth = 0
        self._saved: list[tuple[type, str, Callable]] = []

    def _wrap(self, stage: str, fn: Callable) -> Callable:
        totals, clock = self.totals, time.perf_counter
        timer = self

        if inspect.isgeneratorfunction(fn):  # work done in slices (Pipeline._apply_fix): time each

            @functools.wraps(fn)
            def timed_slices(*a, **kw):
                gen = fn(*a, **kw)
                while True:
                    outer = not timer._depth
                    timer._depth += outer
                    t0 = clock()
                    try:
                        cost = next(gen)
                    except StopIteration as stop:
                        return stop.value
                    finally:
                        if outer:
                            totals[stage] += clock() - t0
                            timer._depth = 0
                    yield cost

            return timed_slices

        @functools.wraps(fn)
        def timed(*a, **kw):
            if timer._depth:
                return fn(*a, **kw)
            timer._depth = 1
            t0 = clock()
            try:
                return fn(*a, **kw)
            finally:
                totals[stage] += clock() - t0
                timer._depth = 0

        return timed

    def __enter__(self) -> _StageTimer:
        for stage, methods in self.targets.items():
            for cls, name in methods:
                fn = cls.__dict__[name]
                self._saved.append((cls, name, fn))
                setattr(cls, name, self._wrap(stage, fn))
        return self

    def __exit__(self, *exc) -> None:
        for cls, name, fn in reversed(self._saved):
            setattr(cls, name, fn)
        self._saved.clear()


def _stage_targets() -> dict[str, list[tuple[type, str]]]:
    from tracker.fusion.filter import FusionFilter
    from tracker.magnetic.demodulation import PulseDemodulator
    from tracker.orientation import OrientationEstimator
    from tracker.pipeline import Pipeline

    return {
        "orientation": [(OrientationEstimator, "update")],
        # the pipeline predicts through predict_prechecked (its inputs checked once per sample)
        "predict": [(FusionFilter, "predict"), (FusionFilter, "predict_prechecked")],
        "update": [(Pipeline, "_apply_fix")],
        "demod": [(PulseDemodulator, "add_sample"), (PulseDemodulator, "add_pulse")],
        "pose": [(Pipeline, "_pose")],
    }


class _Publish:
    """The daemon's publisher on a real zenoh session, a subscriber in this process over loopback."""

    def __init__(self, segments) -> None:
        import zenoh

        from tracker.bench.daemon import free_port
        from tracker.client import session_config
        from tracker.config import ZenohConfig
        from tracker.publisher import ZenohPublisher

        port = free_port()
        cfg = ZenohConfig(mode="peer", listen=(f"tcp/127.0.0.1:{port}",), subject="bench")
        self.pub = ZenohPublisher(cfg, segments)
        self.received = 0
        self.sub_session = zenoh.open(session_config(connect=(f"tcp/127.0.0.1:{port}",)))
        self.sub = self.sub_session.declare_subscriber("wearable/bench/**", self._on)
        deadline = time.monotonic() + 5.0
        while not self.pub.has_subscribers(next(iter(segments))) and time.monotonic() < deadline:
            time.sleep(0.01)

    def _on(self, _sample) -> None:
        self.received += 1

    def close(self) -> None:
        self.sub.undeclare()
        self.sub_session.close()
        self.pub.close()


def measure_method(method: str, records, dids, names, hints, repeats: int, publisher: _Publish | None):
    """Median seconds of the plain run and of each stage, and the sample count."""
    from drivers.samples import BusSample
    from tracker.replay import InputDecoder

    def decode_all() -> list:
        d = InputDecoder()
        items = []
        for ch, t_ns, data in records:
            items += d.feed(ch, data, t_ns)
        return items

    items = decode_all()
    n_samples = sum(isinstance(i, BusSample) for i in items)
    plain, decode, staged = [], [], []
    poses: list = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        decode_all()
        decode.append(time.perf_counter() - t0)
        p = make_pipeline(method, dids, names, hints)
        t0 = time.perf_counter()
        poses = [pose for item in items for pose in p.feed(item)]
        plain.append(time.perf_counter() - t0)
        p = make_pipeline(method, dids, names, hints)
        with _StageTimer(_stage_targets()) as timer:
            t0 = time.perf_counter()
            for item in items:
                p.feed(item)
            total = time.perf_counter() - t0
        st = dict(timer.totals)
        st["other"] = total - sum(st.values())
        staged.append(st)
    publish = []
    if publisher is not None:
        from tracker.payloads import encode_pose_json  # noqa: F401 (publish_pose encodes with it)

        for _ in range(repeats):
            t0 = time.perf_counter()
            for pose in poses:
                publisher.pub.publish_pose(pose)
            publish.append(time.perf_counter() - t0)
    out = {
        "n_samples": n_samples,
        "n_poses": len(poses),
        "plain": statistics.median(plain),
        "decode": statistics.median(decode),
        "publish": statistics.median(publish) if publish else 0.0,
    }
    for stage in ("orientation", "predict", "update", "demod", "pose", "other"):
        out[stage] = statistics.median(s[stage] for s in staged)
    return out


def run(quick: bool = False) -> dict[str, float | int | str]:
    from tracker.pipeline import DEFAULT_METHOD

    repeats = 2 if quick else 5
    records, dids, names, hints = simulated_records()
    n_remote = len(names) - 1
    segments = [n for n in names[1:]]
    publisher = _Publish(segments)
    figures: dict[str, float | int | str] = {"scenario": SCENARIO, "remote_sensors": n_remote,
                                              "repeats": repeats}
    try:
        for method in METHODS_MEASURED:
            m = measure_method(method, records, dids, names, hints, repeats, publisher)
            per = 1e6 / (m["n_samples"] * n_remote)
            total = (m["decode"] + m["plain"] + m["publish"]) * per
            figures[f"pipeline_us_per_sample_{method}"] = round(total, 1)
            for stage in STAGES:
                figures[f"{method}_{stage}_us"] = round(m[stage] * per, 1)
            figures[f"{method}_samples"] = m["n_samples"]
            figures[f"{method}_poses"] = m["n_poses"]
    finally:
        publisher.close()
    figures["pipeline_us_per_sample"] = figures[f"pipeline_us_per_sample_{DEFAULT_METHOD}"]
    figures["pipeline_method"] = DEFAULT_METHOD
    return figures


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(quick="--quick" in sys.argv), indent=2))
