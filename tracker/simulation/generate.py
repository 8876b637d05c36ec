"""Run a scenario with a seed: ground truth (internal rate and 120 Hz) and the MTx outputs.

Time: sample k is at k / rate_hz on the sample clock (scenario time t = k / rate_hz, plus
``sample_offset`` samples for a live run); the internal grid runs ``oversample`` (default 10: 1200 Hz)
times faster, and sample k is internal step j = oversample * k. The run is processed in chunks of
``chunk_samples`` (default 1 s) with the sensor state carried over, and every chunk draws its noise
from its own generator (SeedSequence(seed, spawn_key=(loop, 2, chunk))), so the samples do not
depend on how a caller slices the run: ``generate`` and the live source give identical numbers.

Frames: the scenario is authored in W (X geographic north, Y west, Z up); the truth handed out is in
the tracker's global frame G (X magnetic north, Y west, Z up: W turned by the declination about Z),
quaternions (w, x, y, z) frame-to-G. Frames in the truth:
    "source"      the coil centre, axes = coil axes (the source frame of the magnetic solver)
    "source_imu"  the source's MTx (axes = coil axes, offset by ``imu_offset_m`` in the source frame)
    <sensor name> each remote MTx (the tracked points)
The relative truth the tracker estimates: ``relative_position_m`` = p_sensor - p_source in G (paper
Eq. 7), and the same in the source frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.samples import PulseEvent, ScheduleArmed
from tracker.coil_model import CoilSet
from tracker.simulation.profiles import NoiseProfile, get_profile
from tracker.simulation.scenario import Scenario, load_scenario
from tracker.simulation.sensors import MtxModel, angular_rate_S, specific_force_S
from tracker.simulation.trajectory import Kinematics, compose, fixed, world
from tracker.simulation.world import CoilFailure, Dropout, MagneticWorld

CurrentsAt = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class FrameTruth:
    """Truth of one frame at times t, in G. ``angular_rate_radps`` in G, ``..._body_radps`` in the frame."""

    position_m: np.ndarray  # (T, 3)
    quat_wxyz: np.ndarray  # (T, 4) frame -> G
    velocity_mps: np.ndarray
    acceleration_mps2: np.ndarray
    angular_rate_radps: np.ndarray
    angular_rate_body_radps: np.ndarray

    @staticmethod
    def of(k: Kinematics) -> FrameTruth:
        return FrameTruth(
            k.position_m,
            k.rotation.as_quat(scalar_first=True),
            k.velocity_mps,
            k.acceleration_mps2,
            k.angular_rate_radps,
            k.angular_rate_body_radps(),
        )

    @property
    def rotation(self) -> Rotation:
        return Rotation.from_quat(self.quat_wxyz, scalar_first=True)

    @staticmethod
    def concat(parts: list[FrameTruth]) -> FrameTruth:
        return FrameTruth(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in FrameTruth.__dataclass_fields__)
        )


@dataclass
class Chunk:
    """Samples [k0, k1) of one run."""

    index: np.ndarray  # (K,) sample indices on the sample clock (sample_offset included)
    t_s: np.ndarray  # (K,) sample-clock time
    acc_mps2: np.ndarray  # (K, N, 3) MTx outputs, bus order (source MTx first)
    gyr_radps: np.ndarray
    mag_norm: np.ndarray
    currents_a: np.ndarray  # (K, 3) coil currents at the sample instants
    truth: dict[str, FrameTruth]  # at the sample instants
    internal_t_s: np.ndarray | None = None
    internal_truth: dict[str, FrameTruth] | None = None
    internal_currents_a: np.ndarray | None = None


class Simulator:
    """One repetition (``loop``) of a scenario for a seed, advanced chunk by chunk (in order)."""

    def __init__(
        self,
        scenario: Scenario,
        seed: int = 0,
        profile: str | NoiseProfile = "paper",
        loop: int = 0,
        currents_at: CurrentsAt | None = None,
        vary: bool = True,
        oversample: int = 10,
        chunk_samples: int | None = None,
        sample_offset: int = 0,
    ) -> None:
        if not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, not {seed!r}")
        if oversample < 1:
            raise ValueError(f"oversample must be >= 1, not {oversample}")
        self.seed, self.loop = seed, loop
        self.profile = get_profile(profile)
        self.base = scenario
        var_rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(loop, 0))))
        self.scenario = scenario.varied(var_rng) if vary else scenario
        sc = self.scenario
        self.rate_hz = sc.schedule.rate_hz
        self.dt_sample_s = 1.0 / self.rate_hz
        self.oversample = oversample
        self.dt_internal_s = self.dt_sample_s / oversample
        self.n_samples = max(1, int(round(sc.duration_s * self.rate_hz)))
        self.chunk_samples = chunk_samples or int(round(self.rate_hz))
        self.sample_offset = sample_offset
        self.start_index = int(round(sc.pulse_start_s * self.rate_hz))
        self.coils = CoilSet(sc.coils.turns, sc.coils.radius_m, sc.coils.gain, sc.coils.axes, sc.coils.model)
        self.world = MagneticWorld(sc.earth, self.coils, sc.disturbances)
        self.R_G_W = sc.earth.R_G_W
        self.failures = [d for d in sc.disturbances if isinstance(d, CoilFailure)]
        self.dropouts = [d for d in sc.disturbances if isinstance(d, Dropout)]
        self.currents_at = currents_at if currents_at is not None else self.scheduled_currents
        # The MTx's own errors (bias, scale, misalignment, calibration) are the same in every repetition:
        # the same sensors, switched on once (a looping live run's MTx changed its gyro bias by ~1 deg/s
        # at every seam until 2026-12-24, and its VQF then took ~20 s to learn it again, the cycles failing
        # the gate meanwhile); the noise, the bias walk and the movement's variation are the repetition's.
        model_rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(0, 1))))
        self.models = [
            MtxModel(self.profile, model_rng, self.dt_internal_s, self.dt_sample_s, sc.earth.strength_T)
            for _ in sc.imu_names
        ]
        self._next_chunk = 0

    # -- the coils ------------------------------------------------------------------------------
    def scheduled_currents(self, t_s: np.ndarray) -> np.ndarray:
        """The pulse schedule's currents (PulseSchedule.currents_at) with the scenario's coil failures."""
        sc = self.scenario
        cur = sc.schedule.currents_at(self.start_index + self.sample_offset, t_s, sc.rise_tau_s)
        for f in self.failures:
            rel = np.asarray(t_s) - self.sample_offset * self.dt_sample_s
            cur[(rel >= f.start_s) & (rel < f.end_s), f.coil] = 0.0
        return cur

    def schedule_armed(self) -> ScheduleArmed:
        return ScheduleArmed(self.start_index + self.sample_offset, self.scenario.schedule)

    def pulse_events(self) -> list[PulseEvent]:
        """The pulses that finish within the run, as the coil board would report them."""
        sc = self.scenario
        s = sc.schedule
        out = []
        cycle = 0
        while True:
            for slot, coil in enumerate(s.order):
                k0 = s.pulse_start(self.start_index, cycle, slot)
                k1 = k0 + s.pulse_samples
                if k1 > self.n_samples:
                    return out
                t_on = k0 * self.dt_sample_s
                failed = any(f.coil == coil and f.start_s <= t_on < f.end_s for f in self.failures)
                out.append(
                    PulseEvent(
                        coil,
                        cycle,
                        slot,
                        k0 + self.sample_offset,
                        k1 + self.sample_offset,
                        s.pulse_s,
                        0.0 if failed else s.current_a[coil],
                    )
                )
            cycle += 1

    # -- kinematics -----------------------------------------------------------------------------
    def kinematics_W(self, t_s: np.ndarray) -> dict[str, Kinematics]:
        """Every body, the coil frame "source", "source_imu" and every sensor, in W, at scenario times t."""
        sc = self.scenario
        out: dict[str, Kinematics] = {"world": world(t_s)}
        for b in sc.bodies:
            out[b.name] = compose(out[b.parent], b.trajectory.evaluate(t_s))
        m = sc.source.mount
        src = compose(out[m.body], fixed(t_s, m.position_m, m.rotation))
        out["source"] = src
        out["source_imu"] = compose(src, fixed(t_s, sc.source.imu_offset_m, Rotation.identity()))
        for s in sc.sensors:
            out[s.name] = compose(out[s.body], fixed(t_s, s.position_m, s.rotation))
        return out

    def hemisphere(self) -> tuple[float, float, float]:
        """The hemisphere a user would configure for this mounting: the mean direction of the remote
        sensors from the coil centre at the start, in the source frame (a fix cannot tell q from -q)."""
        tr = self.truth(np.array([0.0]))
        R_GS = tr["source"].rotation[0]
        src = tr["source"].position_m[0]
        u = np.zeros(3)
        for s in self.scenario.sensors:
            d = R_GS.inv().apply(tr[s.name].position_m[0] - src)
            u += d / np.linalg.norm(d)
        u /= np.linalg.norm(u)
        return (float(u[0]), float(u[1]), float(u[2]))

    def truth(self, t_s: np.ndarray) -> dict[str, FrameTruth]:
        """Truth in G of "source", "source_imu" and every sensor at scenario times t."""
        kin = self.kinematics_W(np.asarray(t_s, dtype=float))
        names = ("source", "source_imu") + tuple(s.name for s in self.scenario.sensors)
        return {n: FrameTruth.of(kin[n].rotated(self.R_G_W)) for n in names}

    # -- chunks ---------------------------------------------------------------------------------
    @property
    def n_chunks(self) -> int:
        return math.ceil(self.n_samples / self.chunk_samples)

    def prepare(self, c: int) -> PreparedChunk:
        """Everything of chunk c that does not depend on the coil currents (chunks in order).

        The field at a point is affine in the coil currents (earth + disturbances + sum_k I_k g_k,
        the soft-iron sphere's induced moment included), so it is stored as B0 and the unit-current
        fields g_k; ``advance`` then applies whatever currents the coil board reports."""
        if c != self._next_chunk:
            raise ValueError(f"chunks must be run in order: expected chunk {self._next_chunk}, got {c}")
        if c >= self.n_chunks:
            raise ValueError(f"chunk {c} is past the end of the run ({self.n_chunks} chunks)")
        self._next_chunk += 1
        sc = self.scenario
        D = self.oversample
        k0 = c * self.chunk_samples
        k1 = min(k0 + self.chunk_samples, self.n_samples)
        j0 = max(0, D * k0 - (D - 1))
        j = np.arange(j0, D * (k1 - 1) + 1)
        at = np.arange(k0, k1) * D - j0
        t_int = j * self.dt_internal_s
        kin = self.kinematics_W(t_int)
        src = kin["source"]
        rng = np.random.Generator(
            np.random.PCG64(np.random.SeedSequence(self.seed, spawn_key=(self.loop, 2, c)))
        )
        frames = ["source_imu"] + [s.name for s in sc.sensors]
        K, N, J = k1 - k0, len(frames), len(j)
        acc = np.empty((K, N, 3))
        gyr = np.empty((K, N, 3))
        B0 = np.empty((J, N, 3))
        G = np.empty((J, N, 3, 3))
        mag_draws = []
        zero = np.zeros((J, 3))
        for i, name in enumerate(frames):
            k = kin[name]
            draws = self.models[i].draw(rng, K)
            mag_draws.append(draws["mag"])
            f_S = specific_force_S(k.acceleration_mps2, k.rotation)
            w_S = angular_rate_S(k.angular_rate_radps, k.rotation)
            acc[:, i], gyr[:, i] = self.models[i].process_inertial(f_S, w_S, at, draws)
            inv = k.rotation.inv()
            b0_W = self.world.field_W_T(k.position_m, src.position_m, src.rotation, zero)
            B0[:, i] = inv.apply(b0_W)
            for coil in range(3):
                unit = zero.copy()
                unit[:, coil] = 1.0
                b_W = self.world.field_W_T(k.position_m, src.position_m, src.rotation, unit)
                G[:, i, coil] = inv.apply(b_W - b0_W)
        truth_names = ("source", "source_imu") + tuple(s.name for s in sc.sensors)
        truth_int = {n: FrameTruth.of(kin[n].rotated(self.R_G_W)) for n in truth_names}
        return PreparedChunk(
            k0=k0,
            k1=k1,
            at=at,
            t_clock_s=t_int + self.sample_offset * self.dt_sample_s,
            acc_mps2=acc,
            gyr_radps=gyr,
            B0_S_T=B0,
            G_S_T_per_A=G,
            mag_draws=mag_draws,
            truth_int=truth_int,
            mag_norm=np.full((K, N, 3), np.nan),
            currents_a=np.zeros((J, 3)),
        )

    def advance(self, prep: PreparedChunk, upto: int) -> None:
        """Magnetometer samples of the chunk up to (not including) relative sample ``upto``."""
        a, b = prep.done, min(upto, prep.k1 - prep.k0)
        if b <= a:
            return
        lo = 0 if a == 0 else prep.at[a - 1] + 1
        hi = prep.at[b - 1] + 1
        cur = np.asarray(self.currents_at(prep.t_clock_s[lo:hi]), dtype=float)
        if cur.shape != (hi - lo, 3):
            raise ValueError(f"currents_at returned shape {cur.shape}, expected {(hi - lo, 3)}")
        prep.currents_a[lo:hi] = cur
        at = prep.at[a:b] - lo
        B = prep.B0_S_T[lo:hi] + np.einsum("jk,jikc->jic", cur, prep.G_S_T_per_A[lo:hi])
        for i, model in enumerate(self.models):
            walk, noise = prep.mag_draws[i]
            draws = (None if walk is None else walk[a:b], None if noise is None else noise[a:b])
            prep.mag_norm[a:b, i] = model.process_mag(B[:, i], at, draws)
        prep.done = b

    def finish(self, prep: PreparedChunk, keep_internal: bool = False) -> Chunk:
        """The chunk's outputs (all its samples advanced first), with dropouts applied."""
        self.advance(prep, prep.k1 - prep.k0)
        acc, gyr, mag = prep.acc_mps2.copy(), prep.gyr_radps.copy(), prep.mag_norm.copy()
        t_samples = np.arange(prep.k0, prep.k1) * self.dt_sample_s
        self.apply_dropouts(t_samples, acc, gyr, mag)
        at = prep.at
        truth = {
            n: FrameTruth(*(getattr(ft, f)[at] for f in FrameTruth.__dataclass_fields__))
            for n, ft in prep.truth_int.items()
        }
        chunk = Chunk(
            index=np.arange(prep.k0, prep.k1) + self.sample_offset,
            t_s=t_samples + self.sample_offset * self.dt_sample_s,
            acc_mps2=acc,
            gyr_radps=gyr,
            mag_norm=mag,
            currents_a=prep.currents_a[at],
            truth=truth,
        )
        if keep_internal:
            chunk.internal_t_s = prep.t_clock_s
            chunk.internal_truth = prep.truth_int
            chunk.internal_currents_a = prep.currents_a
        return chunk

    def apply_dropouts(self, t_scenario_s: np.ndarray, *arrays: np.ndarray) -> None:
        """NaN rows for an MTx while it is dropped out (``arrays`` are (K, N, 3), changed in place)."""
        names = self.scenario.imu_names
        for d in self.dropouts:
            i = names.index(d.sensor)
            gone = (t_scenario_s >= d.start_s) & (t_scenario_s < d.end_s)
            for arr in arrays:
                arr[gone, i] = np.nan

    def run_chunk(self, c: int, keep_internal: bool = False) -> Chunk:
        return self.finish(self.prepare(c), keep_internal)


@dataclass
class PreparedChunk:
    """Samples [k0, k1): inertial outputs done, magnetometer pending until the currents are known."""

    k0: int
    k1: int
    at: np.ndarray  # (K,) internal index of each sample within the chunk
    t_clock_s: np.ndarray  # (J,) sample-clock time of each internal step
    acc_mps2: np.ndarray  # (K, N, 3)
    gyr_radps: np.ndarray
    B0_S_T: np.ndarray  # (J, N, 3) field without coil currents, sensor frames
    G_S_T_per_A: np.ndarray  # (J, N, coil, 3) field per ampere in each coil, sensor frames
    mag_draws: list
    truth_int: dict[str, FrameTruth]
    mag_norm: np.ndarray  # (K, N, 3), filled by Simulator.advance
    currents_a: np.ndarray  # (J, 3), filled by Simulator.advance
    done: int = 0  # samples [0, done) of the chunk have their magnetometer values


@dataclass
class SimResult:
    """A whole run: MTx outputs and truth at the sample instants, the internal-rate truth, the pulses."""

    scenario: Scenario  # the varied repetition that was run
    seed: int
    profile: NoiseProfile
    imu_names: tuple[str, ...]
    dids: tuple[int, ...]
    index: np.ndarray  # (K,)
    t_s: np.ndarray  # (K,)
    acc_mps2: np.ndarray  # (K, N, 3)
    gyr_radps: np.ndarray
    mag_norm: np.ndarray
    currents_a: np.ndarray  # (K, 3)
    truth: dict[str, FrameTruth]
    schedule: ScheduleArmed
    pulses: list[PulseEvent]
    internal_t_s: np.ndarray | None = None
    internal_truth: dict[str, FrameTruth] | None = None
    internal_currents_a: np.ndarray | None = None
    rate_hz: float = 120.0
    sensor_names: tuple[str, ...] = field(default_factory=tuple)
    hemisphere: tuple[float, float, float] = (0.0, 0.0, 1.0)  # Simulator.hemisphere: what to configure

    def relative_position_m(self, sensor: str, internal: bool = False) -> np.ndarray:
        """p_sensor - p_source in G (the quantity the tracker estimates, paper Eq. 7)."""
        tr = self.internal_truth if internal else self.truth
        return tr[sensor].position_m - tr["source"].position_m

    def relative_position_source_m(self, sensor: str, internal: bool = False) -> np.ndarray:
        tr = self.internal_truth if internal else self.truth
        return tr["source"].rotation.inv().apply(tr[sensor].position_m - tr["source"].position_m)


def generate(
    scenario: Scenario | str,
    seed: int = 0,
    profile: str | NoiseProfile = "paper",
    *,
    loop: int = 0,
    vary: bool = True,
    keep_internal: bool = True,
    currents_at: CurrentsAt | None = None,
    oversample: int = 10,
) -> SimResult:
    """Run a whole scenario (a Scenario, a name in tracker/simulation/scenarios or a TOML path)."""
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    sim = Simulator(sc, seed, profile, loop=loop, currents_at=currents_at, vary=vary, oversample=oversample)
    chunks = [sim.run_chunk(c, keep_internal) for c in range(sim.n_chunks)]

    def cat(attr):
        return np.concatenate([getattr(ch, attr) for ch in chunks])

    res = SimResult(
        scenario=sim.scenario,
        seed=seed,
        profile=sim.profile,
        imu_names=sim.scenario.imu_names,
        dids=sim.scenario.dids,
        index=cat("index"),
        t_s=cat("t_s"),
        acc_mps2=cat("acc_mps2"),
        gyr_radps=cat("gyr_radps"),
        mag_norm=cat("mag_norm"),
        currents_a=cat("currents_a"),
        truth={n: FrameTruth.concat([ch.truth[n] for ch in chunks]) for n in chunks[0].truth},
        schedule=sim.schedule_armed(),
        pulses=sim.pulse_events(),
        rate_hz=sim.rate_hz,
        sensor_names=tuple(s.name for s in sim.scenario.sensors),
        hemisphere=sim.hemisphere(),
    )
    if keep_internal:
        res.internal_t_s = cat("internal_t_s")
        res.internal_truth = {
            n: FrameTruth.concat([ch.internal_truth[n] for ch in chunks]) for n in chunks[0].internal_truth
        }
        res.internal_currents_a = cat("internal_currents_a")
    return res
