"""The live sample source of the simulated Xbus Master: incremental, looping, and equal to generate()."""

import numpy as np
from sim_helpers import scenario_doc

from tracker.simulation.generate import generate
from tracker.simulation.live import LiveSource
from tracker.simulation.scenario import parse_scenario


def small():
    doc = scenario_doc(
        [
            {
                "name": "b",
                "parent": "src",
                "position": [0.3, 0.1, 0.1],
                "periodic": [
                    {"quantity": "orientation", "axis": 1, "amplitude": 20, "frequency_hz": 0.8},
                    {"quantity": "position", "axis": "z", "amplitude": 0.05, "frequency_hz": 0.5},
                ],
            }
        ],
        [{"name": "s", "body": "b"}],
        duration=2.5,
        extra={"pulses": {"start_s": 0.5}},
    )
    return parse_scenario(doc, "small.toml")


def test_live_equals_generate_bit_for_bit_and_loops():
    sc = small()
    src = LiveSource(sc, seed=9, profile="paper")
    L = src.samples_per_loop
    assert L == 300 and src.dids == sc.dids
    out = [src(n) for n in range(2 * L + 10)]
    acc = np.array([o[0] for o in out])
    gyr = np.array([o[1] for o in out])
    mag = np.array([o[2] for o in out])
    r0 = generate(sc, seed=9, profile="paper", keep_internal=False)
    assert np.array_equal(acc[:L], r0.acc_mps2) and np.array_equal(gyr[:L], r0.gyr_radps)
    assert np.array_equal(mag[:L], r0.mag_norm)
    # the second repetition is another run (its own variation and noise), not a copy, on the same MTx
    r1 = generate(sc, seed=9, profile="paper", keep_internal=False, loop=1)
    assert np.array_equal(acc[L : 2 * L], r1.acc_mps2)
    assert not np.array_equal(acc[L : 2 * L], acc[:L])
    from tracker.simulation.generate import Simulator

    first, second = (Simulator(sc, 9, "paper", loop=k).models for k in (0, 1))
    for a, b in zip(first, second, strict=True):
        for triad in ("acc", "gyr", "mag"):
            assert np.array_equal(getattr(a, triad).bias0, getattr(b, triad).bias0)
    assert np.any(first[0].gyr.bias0)
    # without a board the schedule runs on across the seam (cycle of 72 samples from sample 60)
    np.testing.assert_array_equal(LiveSource(sc, seed=9)(L + 12)[2], mag[L + 12])


def test_live_uses_the_board_currents_as_they_come():
    """The board decides its pulses tick by tick: the source must ask for currents per sample."""
    sc = small()
    fired = []

    def currents_at(t):
        fired.append(np.max(t))
        out = np.zeros((len(t), 3))
        out[(t >= 1.0) & (t < 1.06), 2] = 1.5  # one Z pulse at 1.0 s
        return out

    src = LiveSource(sc, seed=1, profile="noiseless", currents_at=currents_at)
    quiet = LiveSource(sc, seed=1, profile="noiseless", currents_at=lambda t: np.zeros((len(t), 3)))
    assert np.array_equal(src(119)[2], quiet(119)[2])
    assert max(fired) <= 119 / 120 + 1e-12  # never asked about the future
    during = src(124)[2][1]
    assert np.linalg.norm(during - quiet(124)[2][1]) > 0.01
    assert max(fired) <= 124 / 120 + 1e-12
    # going back replays the same numbers
    assert np.array_equal(src(124)[2][1], during)


def test_prepared_ahead_the_stream_is_the_same_and_still_follows_the_board():
    """LiveSource.prepare_ahead (the benchmark's rig): the current-free part computed up front for a
    repetition and a half gives the same samples as computing it chunk by chunk while streaming, past
    the prepared span too, with the currents still asked for sample by sample (never the future)."""
    sc = small()
    asked = []

    def currents_at(t):
        asked.append(np.max(t))
        out = np.zeros((len(t), 3))
        out[(t % 0.6 >= 0.3) & (t % 0.6 < 0.36), 1] = 1.5  # a Y pulse in every 0.6 s
        return out

    lazy = LiveSource(sc, seed=4, profile="paper", currents_at=currents_at, chunk_samples=12)
    ahead = LiveSource(sc, seed=4, profile="paper", currents_at=currents_at, chunk_samples=12)
    L = ahead.samples_per_loop
    ahead.prepare_ahead(L + L // 2)
    assert len(ahead._ahead) == 2 and not asked  # nothing of the magnetometer yet
    for n in range(2 * L + 30):
        a, b = lazy(n), ahead(n)
        assert max(asked) <= n / 120 + 1e-12
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)
    assert not ahead._ahead  # both prepared repetitions were streamed from
    assert any(np.any(currents_at(np.array([n / 120]))) for n in range(2 * L + 30))  # pulses in it
