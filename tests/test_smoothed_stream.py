"""The daemon's smoothed stream ([tracking] smoothed_lag_s): tracker.smoothing.SmoothedRun run beside
the live pipeline, its poses taken as they become final (``ready``). The same poses as feeding the
smoother item by item, about lag + horizon behind, and more accurate than the causal ones."""

from __future__ import annotations

import numpy as np
import pytest

from tracker.evaluation.report import pipeline_options
from tracker.evaluation.table import pipeline_for_sim, records_of
from tracker.pose import PoseFlags
from tracker.replay import InputDecoder
from tracker.simulation.generate import generate
from tracker.smoothing import LIVE_HORIZON_S, LIVE_WINDOW_S, SmoothedRun

LAG_S = 0.3


@pytest.fixture(scope="module")
def sim():
    return generate("arm_abduction", seed=0, profile="paper", keep_internal=False)


def _rms_mm(res, poses) -> float:
    k0, truth = int(res.index[0]), res.relative_position_m("upper_arm")
    e = [np.linalg.norm(p.position_m - truth[p.index - k0]) for p in poses if p.index - k0 >= 240]
    return 1e3 * float(np.sqrt(np.mean(np.square(e))))


@pytest.mark.parametrize("method", ["tight-early", "tight-joint"])  # the latter: zero velocity, the joint
def test_the_live_smoothed_stream_is_the_smoothers_own_later_and_better(sim, method):
    options = pipeline_options(method, "paper")
    # as the daemon does: each chunk's items through the pipeline (its causal poses out first), then
    # the smoothed poses that became final
    live = pipeline_for_sim(sim, options)
    run = SmoothedRun(live, window_s=LIVE_WINDOW_S, lag_s=LAG_S, horizon_s=LIVE_HORIZON_S)
    decoder = InputDecoder()
    causal, smoothed, behind = [], [], []
    for ch, t, data in records_of(sim):
        for item in decoder.feed(ch, data, t):
            causal += [p for p in live.feed_iter(item)]
        live.run_deferred()
        new = run.ready()
        behind += [live.last_index - p.index for p in new]
        smoothed += new
    # item by item, as tracker replay --smooth feeds it
    other = pipeline_for_sim(sim, options)
    offline = SmoothedRun(other, window_s=LIVE_WINDOW_S, lag_s=LAG_S, horizon_s=LIVE_HORIZON_S)
    decoder = InputDecoder()
    reference = [p for ch, t, data in records_of(sim) for item in decoder.feed(ch, data, t)
                 for p in offline.feed(item)]
    assert len(smoothed) == len(reference) > 0.9 * len(causal)
    for a, b in zip(smoothed, reference, strict=True):
        assert a.index == b.index and a.flags & PoseFlags.SMOOTHED
        assert np.array_equal(a.position_m, b.position_m) and np.array_equal(a.covariance, b.covariance)
    # behind the causal poses by the horizon, the lag and up to a chunk of the smoother
    lo = (LIVE_HORIZON_S + LAG_S) * 120
    assert lo <= np.median(behind) <= lo + LIVE_WINDOW_S * 120 + 4, np.median(behind)
    # measured: 6.6 against 12.1 mm (tight-early), 4.9 against 6.9 (tight-joint, whose causal poses
    # leave less to smooth); 104 samples behind (median)
    ratio = 0.7 if method == "tight-early" else 0.8
    assert _rms_mm(sim, smoothed) < ratio * _rms_mm(sim, [p for p in causal if p.segment == "upper_arm"])


def test_a_negative_horizon_is_refused(sim):
    with pytest.raises(ValueError, match="horizon_s"):
        SmoothedRun(pipeline_for_sim(sim, pipeline_options("tight-early", "paper")), horizon_s=-1.0)


def test_smoothing_goes_on_across_a_gap_of_unknown_motion(sim):
    """A link lost for 0.42 s while the arm moves (50 samples, past PipelineOptions.gap_unknown_after_s):
    the filter bridges it as one transition of unknown motion (FusionFilter.predict_unknown_motion),
    whose record spans the gap; the smoother runs backwards through it (it raised "records must be
    consecutive steps" until 2026-12-24, and the live stream stayed dead after it)."""
    from drivers.samples import BusSample

    options = pipeline_options("tight-still", "paper")
    k0 = int(sim.index[0])
    gap = range(k0 + 1450, k0 + 1500)
    decoder = InputDecoder()
    items = [item for ch, t, data in records_of(sim) for item in decoder.feed(ch, data, t)
             if not (isinstance(item, BusSample) and item.index in gap)]
    causal = [p for p in pipeline_for_sim(sim, options).run(items) if p.segment == "upper_arm"]
    smoothed = [p for p in SmoothedRun(pipeline_for_sim(sim, options)).run(items) if p.segment == "upper_arm"]
    after = [p.index for p in causal if p.index > gap[-1]]
    assert after and set(after) <= {p.index for p in smoothed}  # the last sample's too
    assert not any(p.index in gap for p in causal + smoothed)
    assert _rms_mm(sim, smoothed) < 0.8 * _rms_mm(sim, causal)


def test_smoothed_poses_of_several_segments_come_in_time_order():
    """Each segment's smoother emits a window at a time; the run hands them out by sample (a 7-MTx
    replay --smooth went back by up to 392 samples at each segment's turn until 2026-12-24)."""
    from regression_support import HERE

    from drivers.recording import RecordingReader
    from tracker.replay import INPUT_CHANNELS, pipeline_for_recording, pipeline_inputs
    from tracker.smoothing import smoothed_poses

    reader = RecordingReader(HERE / "walk7-4s.mcap")
    items = pipeline_inputs(reader.messages(*INPUT_CHANNELS))
    poses = list(smoothed_poses(items, pipeline_for_recording(reader)))
    assert len({p.segment for p in poses}) == 6
    assert [p.index for p in poses] == sorted(p.index for p in poses)
