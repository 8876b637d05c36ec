"""A ferromagnetic disturbance near the sensor (tracker/simulation/world.py: a steel sphere of 4 cm radius,
mu_r = 1000, 8 cm from the upper-arm MTx's path in arm_abduction), through the whole byte path (the
devices' bytes -> decoder -> pipeline, method "tight" with gating): the rejected updates are counted,
the disturbance flag is raised, and the filter does not diverge (it is back within centimetres at the
end, at rest). The same run without the sphere is the control."""

from __future__ import annotations

import copy
import tomllib
from dataclasses import replace

import numpy as np
import pytest

from tracker.evaluation.table import records_of
from tracker.pipeline import Pipeline, method_options
from tracker.pose import PoseFlags
from tracker.replay import options_for_profile, run_records
from tracker.simulation.generate import generate
from tracker.simulation.scenario import SCENARIO_DIR, parse_scenario

SPHERE = {"kind": "ferromagnetic", "center": [0.10, -0.32, 1.12], "radius": 0.04,
          "relative_permeability": 1000.0}


def _run(disturbed: bool) -> dict:
    doc = tomllib.loads((SCENARIO_DIR / "arm_abduction.toml").read_text())
    doc = copy.deepcopy(doc)
    if disturbed:
        doc["disturbance"] = [SPHERE]
    res = generate(parse_scenario(doc, "arm_abduction+sphere"), seed=0, keep_internal=False)
    names = res.imu_names
    q0 = res.relative_position_source_m(names[1])[0]
    o = options_for_profile(method_options("tight"), "paper")
    o = replace(o, source_imu_offset_m=tuple(res.scenario.source.imu_offset_m),
                magnetic=replace(o.magnetic, hemisphere=tuple(q0 / np.linalg.norm(q0))))
    p = Pipeline(res.dids[0], {res.dids[1]: names[1]}, o)
    poses = list(run_records(records_of(res), p))
    truth = res.relative_position_m(names[1])
    row = {int(k): i for i, k in enumerate(res.index)}
    err = np.array([np.linalg.norm(q.position_m - truth[row[q.index]]) for q in poses])
    t = np.array([q.index for q in poses]) / res.rate_hz
    return {"poses": poses, "err": err, "t": t, "stats": p.segment_stats()[names[1]], "end_s": t.max()}


@pytest.fixture(scope="module")
def runs():
    return _run(False), _run(True)


def test_the_disturbance_is_detected_rejected_updates_counted_and_flagged(runs):
    clean, dist = runs
    assert dist["stats"].updates_rejected >= clean["stats"].updates_rejected + 5
    flagged = [q for q in dist["poses"] if q.flags & PoseFlags.MAGNETIC_DISTURBANCE]
    assert len(flagged) > 120
    assert not [q for q in clean["poses"] if q.flags & PoseFlags.MAGNETIC_DISTURBANCE]  # the control


def test_the_filter_does_not_diverge_under_the_disturbance(runs):
    clean, dist = runs
    assert len(dist["poses"]) >= 0.95 * len(clean["poses"])  # tracking all along
    assert all(np.isfinite(q.position_m).all() and np.isfinite(q.covariance).all() for q in dist["poses"])
    assert dist["err"].max() < 1.0  # bounded while disturbed
    end = dist["t"] > dist["end_s"] - 2.0  # at rest at the end, the sphere still there
    assert dist["err"][end].max() < 0.05
    assert clean["err"][end].max() < 0.05
