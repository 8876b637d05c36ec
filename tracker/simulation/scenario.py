"""Scenario files (TOML): the bodies, their motion, the source, the sensors, the world; loaded and checked.

The format is documented in tracker/simulation/scenarios/README.md. Every problem is reported as
``ScenarioError("<file>: <key>: <problem>")`` (a ValueError), naming the file, the key path (e.g.
``body 'arm'.keyframes[3].t``) and what is wrong, so a user writing a scenario can fix it. Unknown keys
are errors too (a typo must not be ignored silently).

Numbers of the movement (keyframes, mounts, periodic amplitudes) are in the file's ``[units]``; keys
that end in a unit (``_m``, ``_s``, ``_hz``, ``_deg``, ``_uT``, ``_a``, ``_mm``) are in that unit.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.samples import COIL_NAMES, PulseSchedule
from tracker.simulation.trajectory import Channels, Periodic, Trajectory, _intrinsic_axes
from tracker.simulation.world import CoilFailure, Dropout, EarthField, FerromagneticSphere, Magnet

# package data, so an installed tracker (pip install ., not only -e) has its library: the embedded
# default's simulated rig, tracker simulate and tracker eval load their scenarios from here
SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"

LENGTH_UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}
ANGLE_UNITS = {"deg": math.pi / 180.0, "rad": 1.0}
TIME_UNITS = {"s": 1.0, "ms": 1e-3}
WORLD = "world"


class ScenarioError(ValueError):
    def __init__(self, file: str, key: str, problem: str) -> None:
        super().__init__(f"{file}: {key}: {problem}")
        self.file, self.key, self.problem = file, key, problem


@dataclass(frozen=True)
class Body:
    name: str
    parent: str  # "world" or another body
    trajectory: Trajectory


@dataclass(frozen=True)
class Mount:
    """A rigid mount on a body: an MTx (remote sensor) or the coil centre."""

    name: str
    body: str
    position_m: np.ndarray  # in the body frame
    rotation: Rotation  # mount frame -> body frame
    did: int


@dataclass(frozen=True)
class Source:
    mount: Mount  # the coil centre and coil axes (source frame)
    imu_offset_m: np.ndarray  # the source MTx from the coil centre, source frame; its axes = coil axes
    imu_name: str
    imu_did: int


@dataclass(frozen=True)
class CoilSpec:
    turns: int = 50
    radius_m: float = 0.0275
    gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    axes: np.ndarray = field(default_factory=lambda: np.eye(3))  # column k = coil k, source frame
    model: str = "loop"


@dataclass(frozen=True)
class Scenario:
    name: str
    file: str
    duration_s: float
    bodies: tuple[Body, ...]  # parents before children
    source: Source
    sensors: tuple[Mount, ...]  # remote MTx, in bus order after the source MTx
    earth: EarthField = field(default_factory=EarthField)
    schedule: PulseSchedule = field(default_factory=PulseSchedule)
    pulse_start_s: float = 1.0
    rise_tau_s: float = 0.5e-3
    coils: CoilSpec = field(default_factory=CoilSpec)
    disturbances: tuple = ()
    amplitude_sd: float = 0.1
    tempo_sd: float = 0.05
    description: str = ""
    segment: str = ""
    movement: str = ""
    paper: dict = field(default_factory=dict)
    text: str = ""  # the file's text (kept for recordings)

    @property
    def imu_names(self) -> tuple[str, ...]:
        """MTx in bus order: the source MTx (BID 1), then the remote sensors."""
        return (self.source.imu_name,) + tuple(s.name for s in self.sensors)

    @property
    def dids(self) -> tuple[int, ...]:
        return (self.source.imu_did,) + tuple(s.did for s in self.sensors)

    def body(self, name: str) -> Body:
        for b in self.bodies:
            if b.name == name:
                return b
        raise KeyError(name)

    def varied(self, rng: np.random.Generator) -> Scenario:
        """One repetition: movement amplitudes scaled per body by 1 + amplitude_sd N(0, 1), the tempo
        of the whole scenario by 1 + tempo_sd N(0, 1) (both clipped to +-3 SD and to [0.5, 1.5])."""
        tempo = float(np.clip(1.0 + self.tempo_sd * np.clip(rng.standard_normal(), -3, 3), 0.5, 1.5))
        bodies = []
        for b in self.bodies:
            amp = float(np.clip(1.0 + self.amplitude_sd * np.clip(rng.standard_normal(), -3, 3), 0.5, 1.5))
            bodies.append(replace(b, trajectory=vary_trajectory(b.trajectory, amp, tempo)))
        return replace(self, bodies=tuple(bodies))


def vary_trajectory(tr: Trajectory, amplitude: float, tempo: float) -> Trajectory:
    """Scale displacements from the first keyframe by ``amplitude``; speed time up by ``tempo``.

    t' = t / tempo; x' = x0 + amplitude (x - x0); x'' derivatives scale by amplitude tempo^k.
    """
    t = tr._t / tempo
    v0 = tr._v[:1]
    val = v0 + amplitude * (tr._v - v0)
    d1 = amplitude * tempo * tr._d1
    d2 = amplitude * tempo * tempo * tr._d2
    periodic = tuple(
        replace(
            p,
            amplitude=p.amplitude * amplitude,
            frequency_hz=p.frequency_hz * tempo,
            envelope_s=None if p.envelope_s is None else tuple(e / tempo for e in p.envelope_s),
        )
        for p in tr.periodic
    )
    return Trajectory(Channels(t, val, d1, d2), tr.euler_seq, periodic, tr.interpolation)


# ---- parsing ------------------------------------------------------------------------------------


def find_scenario(name_or_path: str | Path) -> Path:
    """A path to a TOML file, or the name of one in SCENARIO_DIR (``bench``, ``arm_abduction``...)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ScenarioError(str(p), "file", "no such scenario file")
        return p
    cand = SCENARIO_DIR / f"{name_or_path}.toml"
    if not cand.is_file():
        names = ", ".join(sorted(q.stem for q in SCENARIO_DIR.glob("*.toml")))
        raise ScenarioError(str(cand), "scenario", f"no scenario named {str(name_or_path)!r}; known: {names}")
    return cand


def load_scenario(name_or_path: str | Path) -> Scenario:
    path = find_scenario(name_or_path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise ScenarioError(str(path), "toml", f"not UTF-8 text: byte {e.start}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(str(path), "toml", f"not valid TOML: {e}") from None
    return parse_scenario(doc, str(path), text)


def library(directory: Path = SCENARIO_DIR) -> list[dict[str, Any]]:
    """The scenario table: name, segment, movement, file and the paper's Table I row (may be empty)."""
    rows = []
    for path in sorted(directory.glob("*.toml")):
        sc = load_scenario(path)
        rows.append(
            {
                "name": sc.name,
                "segment": sc.segment,
                "movement": sc.movement,
                "duration_s": sc.duration_s,
                "file": str(path),
                "paper": dict(sc.paper),
            }
        )
    return rows


class _Reader:
    def __init__(self, file: str) -> None:
        self.file = file

    def fail(self, key: str, problem: str) -> ScenarioError:
        return ScenarioError(self.file, key, problem)

    def table(self, doc: dict, key: str, where: str, required: bool, allowed: set[str]) -> dict:
        full = f"{where}.{key}" if where else key
        if key not in doc:
            if required:
                raise self.fail(full, "missing table")
            return {}
        t = doc[key]
        if not isinstance(t, dict):
            raise self.fail(full, f"must be a table, not {type(t).__name__}")
        self.only(t, full, allowed)
        return t

    def only(self, t: dict, where: str, allowed: set[str]) -> None:
        extra = sorted(set(t) - allowed)
        if extra:
            key = f"{where}.{extra[0]}" if where else extra[0]
            raise self.fail(key, f"unknown key (allowed: {', '.join(sorted(allowed))})")

    def get(self, t: dict, key: str, where: str, kind: type | tuple, default: Any = ...) -> Any:
        full = f"{where}.{key}" if where else key
        if key not in t:
            if default is ...:
                raise self.fail(full, "missing key")
            return default
        v = t[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if float in kinds and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if isinstance(v, bool) and bool not in kinds or not isinstance(v, kinds):
            names = " or ".join(k.__name__ for k in kinds)
            raise self.fail(full, f"must be {names}, not {type(v).__name__} {v!r}")
        if isinstance(v, float) and not math.isfinite(v):
            raise self.fail(full, f"must be finite, not {v}")
        return v

    def number(self, t, key, where, default=..., positive=False, nonneg=False) -> float:
        v = self.get(t, key, where, float, default)
        full = f"{where}.{key}"
        if positive and not v > 0:
            raise self.fail(full, f"must be > 0, not {v}")
        if nonneg and not v >= 0:
            raise self.fail(full, f"must be >= 0, not {v}")
        return v

    def vec(self, t, key, where, n=3, default=...) -> np.ndarray:
        v = self.get(t, key, where, list, default)
        full = f"{where}.{key}"
        if v is None or isinstance(v, np.ndarray):
            return v
        if len(v) != n or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v):
            raise self.fail(full, f"must be a list of {n} numbers, not {v!r}")
        arr = np.array(v, dtype=float)
        if not np.all(np.isfinite(arr)):
            raise self.fail(full, f"must be finite, not {v!r}")
        return arr

    def unit(self, t, key, where, units: dict[str, float]) -> float:
        name = self.get(t, key, where, str)
        if name not in units:
            raise self.fail(f"{where}.{key}", f"unknown unit {name!r} (known: {', '.join(units)})")
        return units[name]


def parse_scenario(doc: dict, file: str = "<scenario>", text: str = "") -> Scenario:
    """Check a parsed TOML document and build the Scenario (SI units inside)."""
    r = _Reader(file)
    r.only(
        doc,
        "",
        {
            "scenario",
            "units",
            "paper",
            "variation",
            "earth",
            "pulses",
            "coils",
            "source",
            "body",
            "sensor",
            "disturbance",
        },
    )
    head = r.table(doc, "scenario", "", True, {"name", "description", "duration", "segment", "movement"})
    units = r.table(doc, "units", "", True, {"length", "angle", "time", "euler"})
    L = r.unit(units, "length", "units", LENGTH_UNITS)
    A = r.unit(units, "angle", "units", ANGLE_UNITS)
    T = r.unit(units, "time", "units", TIME_UNITS)
    euler = r.get(units, "euler", "units", str)
    try:
        _intrinsic_axes(euler)
    except ValueError as e:
        raise r.fail("units.euler", f"unknown axes convention: {e}") from None

    name = r.get(head, "name", "scenario", str)
    duration_s = r.number(head, "duration", "scenario", positive=True) * T

    paper_t = r.table(
        doc,
        "paper",
        "",
        False,
        {
            "position_rms_mm",
            "position_sd_mm",
            "orientation_rms_deg",
            "orientation_sd_deg",
            "distance_range_m",
            "note",
        },
    )
    paper: dict[str, Any] = {}
    for k in ("position_rms_mm", "position_sd_mm", "orientation_rms_deg", "orientation_sd_deg"):
        if k in paper_t:
            paper[k] = r.number(paper_t, k, "paper", nonneg=True)
    if "distance_range_m" in paper_t:
        paper["distance_range_m"] = tuple(r.vec(paper_t, "distance_range_m", "paper", n=2))
    if "note" in paper_t:
        paper["note"] = r.get(paper_t, "note", "paper", str)

    var = r.table(doc, "variation", "", False, {"amplitude_sd", "tempo_sd"})
    amplitude_sd = r.number(var, "amplitude_sd", "variation", 0.1, nonneg=True)
    tempo_sd = r.number(var, "tempo_sd", "variation", 0.05, nonneg=True)

    earth_t = r.table(doc, "earth", "", False, {"strength_uT", "inclination_deg", "declination_deg"})
    earth = EarthField(
        r.number(earth_t, "strength_uT", "earth", 48.9, positive=True) * 1e-6,
        r.number(earth_t, "inclination_deg", "earth", 67.3),
        r.number(earth_t, "declination_deg", "earth", 0.2),
    )
    if not -90 <= earth.inclination_deg <= 90:
        raise r.fail("earth.inclination_deg", f"must be within [-90, 90], not {earth.inclination_deg}")

    schedule, pulse_start_s, rise_tau_s = _parse_pulses(r, doc)
    coils = _parse_coils(r, doc)
    bodies = _parse_bodies(r, doc, L, A, T, euler)
    body_names = {b.name for b in bodies}

    src_t = r.table(
        doc, "source", "", True, {"body", "position", "orientation", "imu_offset_m", "imu_name", "imu_did"}
    )
    src_body = r.get(src_t, "body", "source", str)
    if src_body not in body_names:
        raise r.fail("source.body", f"no body named {src_body!r} (bodies: {', '.join(sorted(body_names))})")
    src_mount = Mount(
        "coils",
        src_body,
        r.vec(src_t, "position", "source", default=np.zeros(3)) * L,
        Rotation.from_euler(euler, r.vec(src_t, "orientation", "source", default=np.zeros(3)) * A),
        0,
    )
    source = Source(
        src_mount,
        r.vec(src_t, "imu_offset_m", "source", default=np.array([0.0, 0.0, 0.07])),
        r.get(src_t, "imu_name", "source", str, "source"),
        r.get(src_t, "imu_did", "source", int, 0x00300100),
    )

    sensors = []
    raw_sensors = r.get(doc, "sensor", "", list, [])
    if not raw_sensors:
        raise r.fail("sensor", "missing: a scenario needs at least one [[sensor]]")
    seen = {source.imu_name}
    for i, s in enumerate(raw_sensors):
        where = f"sensor[{i}]"
        if not isinstance(s, dict):
            raise r.fail(where, "must be a table")
        r.only(s, where, {"name", "body", "position", "orientation", "did"})
        sname = r.get(s, "name", where, str)
        where = f"sensor '{sname}'"
        if sname in seen:
            raise r.fail(f"{where}.name", "duplicate MTx name")
        seen.add(sname)
        sbody = r.get(s, "body", where, str)
        if sbody not in body_names:
            raise r.fail(
                f"{where}.body", f"no body named {sbody!r} (bodies: {', '.join(sorted(body_names))})"
            )
        sensors.append(
            Mount(
                sname,
                sbody,
                r.vec(s, "position", where, default=np.zeros(3)) * L,
                Rotation.from_euler(euler, r.vec(s, "orientation", where, default=np.zeros(3)) * A),
                r.get(s, "did", where, int, 0x00300101 + i),
            )
        )

    disturbances = _parse_disturbances(r, doc, L, T, seen, duration_s)
    sc = Scenario(
        name=name,
        file=file,
        duration_s=duration_s,
        bodies=bodies,
        source=source,
        sensors=tuple(sensors),
        earth=earth,
        schedule=schedule,
        pulse_start_s=pulse_start_s,
        rise_tau_s=rise_tau_s,
        coils=coils,
        disturbances=tuple(disturbances),
        amplitude_sd=amplitude_sd,
        tempo_sd=tempo_sd,
        description=r.get(head, "description", "scenario", str, ""),
        segment=r.get(head, "segment", "scenario", str, ""),
        movement=r.get(head, "movement", "scenario", str, ""),
        paper=paper,
        text=text,
    )
    if duration_s * schedule.rate_hz < 1:
        raise r.fail("scenario.duration", "shorter than one sample")
    return sc


def _parse_pulses(r: _Reader, doc: dict) -> tuple[PulseSchedule, float, float]:
    t = r.table(
        doc,
        "pulses",
        "",
        False,
        {"start_s", "pulse_s", "gap_s", "period_s", "order", "current_a", "rise_tau_s", "rate_hz"},
    )
    order_names = r.get(t, "order", "pulses", list, list(COIL_NAMES))
    order = []
    for j, c in enumerate(order_names):
        if c not in COIL_NAMES:
            raise r.fail(f"pulses.order[{j}]", f"unknown coil {c!r} (coils: X, Y, Z)")
        order.append(COIL_NAMES.index(c))
    sched = PulseSchedule(
        rate_hz=r.number(t, "rate_hz", "pulses", 120.0, positive=True),
        pulse_s=r.number(t, "pulse_s", "pulses", 0.060, positive=True),
        gap_s=r.number(t, "gap_s", "pulses", 0.040, nonneg=True),
        period_s=r.number(t, "period_s", "pulses", 0.600, positive=True),
        order=tuple(order),
        current_a=tuple(r.vec(t, "current_a", "pulses", default=np.array([1.5, 1.5, 1.5]))),
    )
    try:
        sched.validate()
    except ValueError as e:
        raise r.fail("pulses", str(e)) from None
    start_s = r.number(t, "start_s", "pulses", 1.0, nonneg=True)
    n = start_s * sched.rate_hz
    if abs(n - round(n)) > 1e-6:
        raise r.fail(
            "pulses.start_s", f"{start_s} s is not a whole number of samples at {sched.rate_hz:g} Hz"
        )
    return sched, start_s, r.number(t, "rise_tau_s", "pulses", 0.5e-3, nonneg=True)


def _parse_coils(r: _Reader, doc: dict) -> CoilSpec:
    t = r.table(doc, "coils", "", False, {"turns", "radius_m", "gain", "misalignment_deg", "model"})
    model = r.get(t, "model", "coils", str, "loop")
    if model not in ("loop", "dipole"):
        raise r.fail("coils.model", f"unknown coil model {model!r} (loop, dipole)")
    turns = r.get(t, "turns", "coils", int, 50)
    if turns <= 0:
        raise r.fail("coils.turns", f"must be > 0, not {turns}")
    axes = np.eye(3)
    mis = r.get(t, "misalignment_deg", "coils", list, None)
    if mis is not None:
        if len(mis) != 3:
            raise r.fail("coils.misalignment_deg", "must be 3 rotation vectors (deg), one per coil axis")
        for k in range(3):
            rv = r.vec({"v": mis[k]}, "v", f"coils.misalignment_deg[{k}]")
            axes[:, k] = Rotation.from_rotvec(np.radians(rv)).apply(axes[:, k])
    return CoilSpec(
        turns=turns,
        radius_m=r.number(t, "radius_m", "coils", 0.0275, positive=True),
        gain=tuple(r.vec(t, "gain", "coils", default=np.ones(3))),
        axes=axes,
        model=model,
    )


def _parse_bodies(r: _Reader, doc: dict, L: float, A: float, T: float, euler: str) -> tuple[Body, ...]:
    raw = r.get(doc, "body", "", list, None)
    if not raw:
        raise r.fail("body", "missing: a scenario needs at least one [[body]]")
    specs: dict[str, tuple[str, Trajectory]] = {}
    order: list[str] = []
    for i, b in enumerate(raw):
        where = f"body[{i}]"
        if not isinstance(b, dict):
            raise r.fail(where, "must be a table")
        r.only(
            b,
            where,
            {"name", "parent", "euler", "interpolation", "position", "orientation", "keyframes", "periodic"},
        )
        name = r.get(b, "name", where, str)
        where = f"body '{name}'"
        if name == WORLD or name in specs:
            raise r.fail(f"{where}.name", "duplicate body name" if name in specs else "'world' is reserved")
        parent = r.get(b, "parent", where, str)
        seq = r.get(b, "euler", where, str, euler)
        try:
            _intrinsic_axes(seq)
        except ValueError as e:
            raise r.fail(f"{where}.euler", f"unknown axes convention: {e}") from None
        interp = r.get(b, "interpolation", where, str, "min_jerk")
        if interp not in ("min_jerk", "through"):
            raise r.fail(f"{where}.interpolation", f"unknown interpolation {interp!r} (min_jerk, through)")
        pos0 = r.vec(b, "position", where, default=None)
        ori0 = r.vec(b, "orientation", where, default=None)
        kfs = r.get(b, "keyframes", where, list, [])
        ts, vals, d1s, d2s = [], [], [], []
        prev_p = None if pos0 is None else pos0 * L
        prev_o = None if ori0 is None else ori0 * A
        for j, kf in enumerate(kfs):
            kw = f"{where}.keyframes[{j}]"
            if not isinstance(kf, dict):
                raise r.fail(kw, "must be an inline table {t = ..., position = [...], orientation = [...]}")
            r.only(
                kf,
                kw,
                {
                    "t",
                    "position",
                    "orientation",
                    "velocity",
                    "acceleration",
                    "angle_rate",
                    "angle_acceleration",
                },
            )
            t = r.number(kf, "t", kw) * T
            if ts and t <= ts[-1]:
                raise r.fail(
                    f"{kw}.t",
                    f"keyframes out of time order: t = {t:g} s does not come after t = {ts[-1]:g} s",
                )
            p = r.vec(kf, "position", kw, default=None)
            o = r.vec(kf, "orientation", kw, default=None)
            p = prev_p if p is None else p * L
            o = prev_o if o is None else o * A
            if p is None:
                raise r.fail(f"{kw}.position", "missing key (no earlier keyframe or body position to hold)")
            if o is None:
                raise r.fail(
                    f"{kw}.orientation", "missing key (no earlier keyframe or body orientation to hold)"
                )
            prev_p, prev_o = p, o
            nan3 = np.full(3, np.nan)
            v = r.vec(kf, "velocity", kw, default=None)
            a = r.vec(kf, "acceleration", kw, default=None)
            w = r.vec(kf, "angle_rate", kw, default=None)
            al = r.vec(kf, "angle_acceleration", kw, default=None)
            ts.append(t)
            vals.append(np.concatenate([p, o]))
            d1s.append(np.concatenate([nan3 if v is None else v * L / T, nan3 if w is None else w * A / T]))
            d2s.append(
                np.concatenate([nan3 if a is None else a * L / T**2, nan3 if al is None else al * A / T**2])
            )
        if not ts:
            # a body without keyframes sits still at its position / orientation
            ts = [0.0]
            vals = [
                np.concatenate(
                    [np.zeros(3) if prev_p is None else prev_p, np.zeros(3) if prev_o is None else prev_o]
                )
            ]
            d1s = [np.zeros(6)]
            d2s = [np.zeros(6)]
        periodic = _parse_periodic(r, b, where, L, A, T)
        specs[name] = (
            parent,
            Trajectory(
                Channels(np.array(ts), np.array(vals), np.array(d1s), np.array(d2s)), seq, periodic, interp
            ),
        )
        order.append(name)
    # parents before children; every parent known; no cycles
    out: list[Body] = []
    placed = {WORLD}
    pending = list(order)
    while pending:
        progressed = False
        for name in list(pending):
            parent, traj = specs[name]
            if parent != WORLD and parent not in specs:
                raise r.fail(f"body '{name}'.parent", f"no body named {parent!r}")
            if parent in placed:
                out.append(Body(name, parent, traj))
                placed.add(name)
                pending.remove(name)
                progressed = True
        if not progressed:
            raise r.fail(f"body '{pending[0]}'.parent", "parents form a cycle")
    return tuple(out)


def _parse_periodic(r: _Reader, b: dict, where: str, L: float, A: float, T: float) -> tuple[Periodic, ...]:
    out = []
    for j, p in enumerate(r.get(b, "periodic", where, list, [])):
        pw = f"{where}.periodic[{j}]"
        if not isinstance(p, dict):
            raise r.fail(pw, "must be an inline table {quantity = ..., axis = ..., amplitude = ...}")
        r.only(p, pw, {"quantity", "axis", "amplitude", "frequency_hz", "phase", "envelope"})
        q = r.get(p, "quantity", pw, str)
        if q not in ("position", "orientation"):
            raise r.fail(f"{pw}.quantity", f"unknown quantity {q!r} (position, orientation)")
        axis = r.get(p, "axis", pw, (int, str))
        if isinstance(axis, str):
            if q == "orientation" or axis not in ("x", "y", "z"):
                raise r.fail(
                    f"{pw}.axis",
                    f"unknown axis {axis!r}: position takes x, y, z or 0..2; "
                    "orientation takes the Euler angle's index 0..2",
                )
            axis = "xyz".index(axis)
        if axis not in (0, 1, 2):
            raise r.fail(f"{pw}.axis", f"must be 0, 1 or 2, not {axis}")
        env = r.vec(p, "envelope", pw, n=4, default=None)
        if env is not None:
            env = env * T
            if np.any(np.diff(env) < 0) or env[1] <= env[0] or env[3] <= env[2]:
                raise r.fail(f"{pw}.envelope", "must be [t0, t1, t2, t3] with t0 < t1 <= t2 < t3")
        out.append(
            Periodic(
                q,
                int(axis),
                r.number(p, "amplitude", pw) * (L if q == "position" else A),
                r.number(p, "frequency_hz", pw, nonneg=True),
                r.number(p, "phase", pw, 0.0) * A,
                None if env is None else tuple(float(e) for e in env),
            )
        )
    return tuple(out)


def _parse_disturbances(r: _Reader, doc: dict, L: float, T: float, imu_names: set[str], duration_s: float):
    out = []
    for j, d in enumerate(r.get(doc, "disturbance", "", list, [])):
        dw = f"disturbance[{j}]"
        if not isinstance(d, dict):
            raise r.fail(dw, "must be a table")
        kind = r.get(d, "kind", dw, str)
        if kind == "ferromagnetic":
            r.only(d, dw, {"kind", "center", "radius", "relative_permeability"})
            out.append(
                FerromagneticSphere(
                    tuple(r.vec(d, "center", dw) * L),
                    r.number(d, "radius", dw, positive=True) * L,
                    r.number(d, "relative_permeability", dw, 1000.0, positive=True),
                )
            )
        elif kind == "magnet":
            r.only(d, dw, {"kind", "center", "moment_Am2"})
            out.append(Magnet(tuple(r.vec(d, "center", dw) * L), tuple(r.vec(d, "moment_Am2", dw))))
        elif kind in ("coil_failure", "dropout"):
            who = "coil" if kind == "coil_failure" else "sensor"
            r.only(d, dw, {"kind", who, "start", "end"})
            start = r.number(d, "start", dw, 0.0, nonneg=True) * T
            end = r.number(d, "end", dw, math.inf) * T
            if end <= start:
                raise r.fail(f"{dw}.end", f"must come after start ({start:g} s)")
            if kind == "coil_failure":
                c = r.get(d, "coil", dw, str)
                if c not in COIL_NAMES:
                    raise r.fail(f"{dw}.coil", f"unknown coil {c!r} (X, Y, Z)")
                out.append(CoilFailure(COIL_NAMES.index(c), start, end))
            else:
                s = r.get(d, "sensor", dw, str)
                if s not in imu_names:
                    raise r.fail(f"{dw}.sensor", f"no MTx named {s!r} (MTx: {', '.join(sorted(imu_names))})")
                out.append(Dropout(s, start, end))
        else:
            raise r.fail(
                f"{dw}.kind", f"unknown disturbance {kind!r} (ferromagnetic, magnet, coil_failure, dropout)"
            )
    return out


# ---- long runs (tracker bench replay, tracker eval-long) -------------------------------------------
_WALK_SCENARIO = "arm_walking"
_WALK_END_S = 22.0  # arm_walking walks from 4 s to 22 s at 1.2 m/s, then stops by 24 s and rests to 26 s
_WALK_SPEED_MPS = 1.2


def stretched_walk(duration_s: float) -> Scenario:
    """arm_walking with its steady walking phase lengthened so that the scenario lasts ``duration_s``."""
    path = SCENARIO_DIR / f"{_WALK_SCENARIO}.toml"
    text = path.read_text(encoding="utf-8")
    doc = tomllib.loads(text)
    extra = duration_s - float(doc["scenario"]["duration"])
    if extra < 0:
        raise ValueError(f"stretched_walk: {duration_s} s is shorter than {_WALK_SCENARIO}")
    doc["scenario"]["duration"] = duration_s
    doc["scenario"]["name"] = f"{_WALK_SCENARIO}_{int(duration_s)}s"
    doc.pop("paper", None)
    for body in doc["body"]:
        for kf in body.get("keyframes", []):
            if kf["t"] >= _WALK_END_S:
                kf["t"] += extra
                if "position" in kf and body["parent"] == "world":
                    kf["position"] = [kf["position"][0] + _WALK_SPEED_MPS * extra, *kf["position"][1:]]
        for per in body.get("periodic", []):
            env = per.get("envelope")
            if env:
                per["envelope"] = [e + extra if e >= _WALK_END_S else e for e in env]
    return parse_scenario(doc, f"<{_WALK_SCENARIO} stretched to {duration_s:g} s>", text)
