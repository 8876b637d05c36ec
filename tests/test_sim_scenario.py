"""Scenario files: the shipped library loads and repeats with seeds; bad files name file, key, problem."""

import numpy as np
import pytest

from tracker.simulation.generate import Simulator
from tracker.simulation.scenario import SCENARIO_DIR, ScenarioError, library, load_scenario

GOOD = """
[scenario]
name = "mine"
duration = 5.0

[units]
length = "cm"
angle = "deg"
time = "s"
euler = "ZYX"

[[body]]
name = "base"
parent = "world"
position = [0, 0, 100]

[[body]]
name = "hand"
parent = "base"
keyframes = [
  { t = 0.0, position = [30, 0, 0], orientation = [0, 0, 0] },
  { t = 2.0, position = [40, 5, 0], orientation = [20, 10, 0] },
  { t = 4.0, position = [30, 0, 0] },
]

[source]
body = "base"

[[sensor]]
name = "s1"
body = "hand"
"""


def write(tmp_path, text, name="bad.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_a_user_scenario_in_cm_loads(tmp_path):
    sc = load_scenario(write(tmp_path, GOOD, "mine.toml"))
    assert sc.name == "mine" and sc.imu_names == ("source", "s1")
    k = Simulator(sc, vary=False).kinematics_W(np.array([0.0, 2.0, 4.0]))["s1"]
    np.testing.assert_allclose(k.position_m, [[0.3, 0, 1.0], [0.4, 0.05, 1.0], [0.3, 0, 1.0]], atol=1e-12)
    # the last keyframe held the orientation of the one before
    assert k.rotation[2].magnitude() == pytest.approx(np.radians(np.hypot(20, 10)), rel=0.05)


@pytest.mark.parametrize(
    "old, new, key, problem",
    [
        ('name = "mine"\n', "", "scenario.name", "missing key"),
        ("[units]", "[unitz]", "unitz", "unknown key"),
        ('length = "cm"', 'length = "inch"', "units.length", "unknown unit 'inch'"),
        ('angle = "deg"', 'angle = "grad"', "units.angle", "unknown unit 'grad'"),
        ('euler = "ZYX"', 'euler = "ZZX"', "units.euler", "unknown axes convention"),
        ('euler = "ZYX"', 'euler = "ZyX"', "units.euler", "unknown axes convention"),
        ("{ t = 2.0,", "{ t = -1.0,", "body 'hand'.keyframes[1].t", "keyframes out of time order"),
        ("{ t = 4.0,", "{ t = 2.0,", "body 'hand'.keyframes[2].t", "keyframes out of time order"),
        (
            "{ t = 0.0, position = [30, 0, 0], orientation = [0, 0, 0] }",
            "{ t = 0.0, orientation = [0, 0, 0] }",
            "body 'hand'.keyframes[0].position",
            "missing key",
        ),
        (
            "[30, 0, 0], orientation = [0, 0, 0] }",
            "[30, 0], orientation = [0, 0, 0] }",
            "body 'hand'.keyframes[0].position",
            "list of 3 numbers",
        ),
        ('parent = "base"', 'parent = "bsae"', "body 'hand'.parent", "no body named 'bsae'"),
        ('body = "hand"', 'body = "foot"', "sensor 's1'.body", "no body named 'foot'"),
        ("duration = 5.0", 'duration = "long"', "scenario.duration", "must be float"),
        ("duration = 5.0", "duration = -5.0", "scenario.duration", "must be > 0"),
        ('[source]\nbody = "base"\n', "", "source", "missing table"),
        ('name = "s1"', 'name = "source"', "sensor 'source'.name", "duplicate MTx name"),
        ('parent = "world"', 'parent = "hand"', "body 'base'.parent", "cycle"),
    ],
)
def test_bad_files_name_file_key_and_problem(tmp_path, old, new, key, problem):
    assert old in GOOD
    p = write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(ScenarioError) as e:
        load_scenario(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: {key}: "), msg
    assert problem in msg, msg


def test_not_toml_and_no_such_scenario(tmp_path):
    p = write(tmp_path, "[scenario\nname=")
    with pytest.raises(ScenarioError, match=r"bad\.toml: toml: not valid TOML"):
        load_scenario(p)
    with pytest.raises(ScenarioError, match="no scenario named 'nope'; known: .*arm_abduction"):
        load_scenario("nope")


def test_bad_disturbance_and_periodic(tmp_path):
    text = GOOD + '\n[[disturbance]]\nkind = "volcano"\n'
    with pytest.raises(ScenarioError, match=r"disturbance\[0\]\.kind: unknown disturbance 'volcano'"):
        load_scenario(write(tmp_path, text))
    text = GOOD.replace(
        'name = "hand"\nparent = "base"\n',
        'name = "hand"\nparent = "base"\nperiodic = [{ quantity = "orientation", axis = "x", amplitude = 1, '
        "frequency_hz = 1 }]\n",
    )
    with pytest.raises(ScenarioError, match=r"body 'hand'\.periodic\[0\]\.axis: unknown axis 'x'"):
        load_scenario(write(tmp_path, text))


TABLE_ONE = {
    "bench",
    "t1_flexion",
    "t1_lateroflexion",
    "t1_rotation",
    "t1_walking",
    "arm_flexion",
    "arm_abduction",
    "arm_walking",
    "thigh_walking",
}


def test_the_library_covers_table_one():
    rows = library()
    names = {r["name"] for r in rows}
    assert TABLE_ONE <= names
    for r in rows:
        if r["name"] in TABLE_ONE:  # beyond the paper: scenarios without a row of its (arm_abduction_metal)
            assert r["paper"]["position_rms_mm"] > 0 and r["paper"]["orientation_rms_deg"] > 0, r
        assert 20 <= r["duration_s"] <= 30, r
        assert (SCENARIO_DIR / f"{r['name']}.toml").is_file()


@pytest.mark.parametrize(
    "name, lo, hi",
    [
        ("t1_flexion", 0.43, 0.52),
        ("arm_abduction", 0.36, 0.56),
        ("thigh_walking", 0.40, 0.56),
        ("bench", 0.10, 0.90),
    ],
)
def test_library_geometry(name, lo, hi):
    sim = Simulator(load_scenario(name), seed=0)
    t = np.arange(0, sim.n_samples, 12) / 120.0
    tr = sim.truth(t)
    sensor = sim.scenario.sensors[0].name
    d = np.linalg.norm(tr[sensor].position_m - tr["source"].position_m, axis=1)
    assert lo <= d.min() and d.max() <= hi, (d.min(), d.max())
    if name == "t1_flexion":  # about 45 cm above, 5 cm right, 6 cm forward of the source (Fig. 5)
        np.testing.assert_allclose(
            tr[sensor].position_m[0] - tr["source"].position_m[0], [0.06, -0.05, 0.45], atol=0.005
        )


def test_walking_moves_the_source():
    sim = Simulator(load_scenario("t1_walking"), seed=0)
    t = np.arange(0, sim.n_samples) / 120.0
    src = sim.truth(t)["source"]
    speed = np.linalg.norm(src.velocity_mps[:, :2], axis=1)
    mid = (t > 6) & (t < 20)
    assert 1.0 < speed[mid].mean() < 1.4
    assert np.ptp(src.position_m[mid, 2]) > 0.02  # vertical bounce
    yaw = src.rotation.as_euler("ZYX")[:, 0]
    assert np.ptp(yaw[mid]) > np.radians(5)  # pelvic rotation


def test_ten_repetitions_differ():
    sc = load_scenario("arm_abduction")
    t = np.arange(0, 24 * 120, 6) / 120.0
    curves = []
    for seed in range(10):
        tr = Simulator(sc, seed=seed).truth(t)
        curves.append(np.linalg.norm(tr["upper_arm"].position_m - tr["source"].position_m, axis=1))
    curves = np.array(curves)
    peaks = curves.max(axis=1)
    assert len(set(np.round(peaks, 6))) == 10
    assert np.ptp(peaks) > 0.01  # amplitude variation of centimetres
