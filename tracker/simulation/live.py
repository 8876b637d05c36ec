"""The sample source of the simulated Xbus Master: the simulation, one sample at a time, forever.

``source = LiveSource(scenario, seed, profile, currents_at=board.currents_at)`` is callable as
``source(n) -> (acc (N, 3), gyr (N, 3), mag (N, 3))`` for XM sample n (sample clock n / 120 Hz), the
rows in bus order (source MTx first; ``source.dids``). It loops the scenario: sample n is sample
``n mod L`` of repetition ``n // L`` (L samples per repetition); each repetition is a fresh run with
its own variation of the movement and its own noise (``Simulator(loop=repetition)``), as the paper
repeated each movement, on the same MTx (their errors are the run's: tracker.simulation.generate).
The motion jumps back at the seam of two repetitions; scenarios that end where they start (the arm
and back movements) loop smoothly.

Incremental and bounded: the motion and the current-independent part of the field are computed one
chunk (1 s) ahead; the magnetometer samples are finished sample by sample with the currents that
``currents_at`` (the simulated coil board) reports at that moment, because the board decides a pulse
only when its sync tick arrives. Only the current chunk is kept. For the same seed the numbers equal
``generate(scenario, seed, loop=repetition)`` with the same currents, bit for bit.

Coil failures of the scenario are not applied here: in live use the coil board owns the currents
(inject an open coil into the simulated board instead). MTx dropouts give NaN rows.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from tracker.simulation.generate import CurrentsAt, PreparedChunk, Simulator
from tracker.simulation.profiles import NoiseProfile
from tracker.simulation.scenario import Scenario, load_scenario


class LiveSource:
    def __init__(
        self,
        scenario: Scenario | str | Path,
        seed: int = 0,
        profile: str | NoiseProfile = "paper",
        currents_at: CurrentsAt | None = None,
        *,
        vary: bool = True,
        chunk_samples: int | None = None,
    ) -> None:
        self.scenario = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        self.seed = seed
        self.profile = profile
        self._currents_at = currents_at
        self.vary = vary
        self.chunk_samples = chunk_samples
        probe = self._simulator(0)
        self.samples_per_loop = probe.n_samples
        self.rate_hz = probe.rate_hz
        self.dids = self.scenario.dids
        self.imu_names = self.scenario.imu_names
        self._sim: Simulator | None = None
        self._preps: list[PreparedChunk | None] = []  # this repetition's chunks prepared ahead
        self._prep: PreparedChunk | None = None
        self._loop = -1
        self._chunk = -1
        self._ahead: dict[int, tuple[Simulator, list[PreparedChunk | None]]] = {}

    def prepare_ahead(self, n_samples: int) -> None:
        """Compute now what does not depend on the coil currents for samples [0, n_samples): the
        motion, the inertial outputs, the current-free fields and the unit-current ones, chunk by
        chunk in order, as the stream would. Streaming them then costs only the magnetometer's
        finishing with the board's currents: a benchmark's rig writes its frames on time instead of
        stalling for every chunk it prepares (26 ms per 0.1 s chunk for 2 MTx, 44 ms for 7), which
        sent them in bursts. The numbers are the same (tested); the memory is that of the chunks."""
        L = self.samples_per_loop
        ahead: dict[int, tuple[Simulator, list[PreparedChunk | None]]] = {}
        for loop in range(math.ceil(max(n_samples, 0) / L)):
            sim = self._simulator(loop)
            last = min(n_samples - loop * L, L)
            ahead[loop] = (sim, [sim.prepare(c) for c in range(math.ceil(last / sim.chunk_samples))])
        self._ahead = ahead

    def _simulator(self, loop: int) -> Simulator:
        L = None if loop == 0 else self.samples_per_loop
        sim = Simulator(
            self.scenario,
            self.seed,
            self.profile,
            loop=loop,
            currents_at=self._currents_at,
            vary=self.vary,
            chunk_samples=self.chunk_samples,
            sample_offset=0 if L is None else loop * L,
        )
        if self._currents_at is None:
            # no board: the scenario's own schedule, continuing across repetitions on the sample clock
            sim.currents_at = _absolute_schedule(sim)
        return sim

    def __call__(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if n < 0:
            raise ValueError(f"LiveSource: sample number {n} is negative")
        loop, k = divmod(int(n), self.samples_per_loop)
        if loop != self._loop or self._sim is None:
            self._sim, self._preps = self._ahead.pop(loop, None) or (self._simulator(loop), [])
            self._loop, self._chunk, self._prep = loop, -1, None
        c = k // self._sim.chunk_samples
        if c < self._chunk:
            # going back (a reconnect replays): rebuild this repetition from its start
            self._sim, self._preps = self._simulator(loop), []
            self._chunk, self._prep = -1, None
        while self._chunk < c:
            if self._prep is not None:
                self._sim.advance(self._prep, self._prep.k1 - self._prep.k0)
            self._chunk += 1
            prepared, c_next = self._preps, self._chunk
            if c_next < len(prepared):
                self._prep, prepared[c_next] = prepared[c_next], None  # used once: let it go after
            else:
                self._prep = self._sim.prepare(c_next)
        prep = self._prep
        rel = k - prep.k0
        self._sim.advance(prep, rel + 1)
        acc = prep.acc_mps2[rel].copy()
        gyr = prep.gyr_radps[rel].copy()
        mag = prep.mag_norm[rel].copy()
        t = np.array([k / self.rate_hz])
        self._sim.apply_dropouts(t, acc[None], gyr[None], mag[None])
        return acc, gyr, mag


def _absolute_schedule(sim: Simulator) -> CurrentsAt:
    """The schedule armed once at the first repetition's pulse start, running on across repetitions."""
    sc = sim.scenario

    def currents_at(t_s: np.ndarray) -> np.ndarray:
        return sc.schedule.currents_at(sim.start_index, t_s, sc.rise_tau_s)

    return currents_at
