"""The embedded default's hardware: a simulated Xbus Master and coil board on ptys, in the daemon's process.

``sim://`` in the configuration means: start this rig and open its pty paths as if they were real
devices, so the daemon runs exactly the code it runs on hardware (drivers, taps, decoder, pipeline).

Wiring (as on the body): the XM's sync-out drives the board's sync-in, so the XM's ``on_tick(n)``
calls the board's ``on_sync_tick(n)`` just before sample n is produced; the physics of the live
sample source takes the coil currents from the board (``currents_at``), so the magnetometers see the
pulses the board really fired, when it fired them. The scenario loops (``simulation.loop``).

Device IDs: the simulated bus carries the configuration's DIDs (``devices.source_did`` first, then
``devices.segments`` in file order), mapped onto the scenario's MTx in bus order (its source MTx, then
its sensors), so any configuration names its own segments.

The scenario ``walk`` (the embedded default's) is built here: the library's ``arm_walking`` (walking at
1.2 m/s with arm swing) with more MTx mounted along the arms and the back (upper arm, forearm, T1,
left upper arm, left forearm, neck, in this order): as many as the configuration has segments.
"""

from __future__ import annotations

import asyncio
import copy
import math
import tempfile
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.sim_coil import SimulatedCoilBoard
from drivers.sim_xbus import SimulatedXbusMaster
from tracker.config import Config, ConfigError
from tracker.simulation.live import LiveSource
from tracker.simulation.scenario import SCENARIO_DIR, Scenario, ScenarioError, load_scenario, parse_scenario

BUILTIN_WALK = "walk"
# profile names of the configuration that are not tracker.simulation.profiles names
_PROFILE_ALIASES = {"default": "paper"}

# (name, body, position m in the body frame, orientation deg ZYX) of the MTx "walk" adds, in bus order
_WALK_SENSORS = (
    ("upper_arm", "upper_arm", [0.0, -0.05, -0.25], [-90.0, 90.0, 0.0]),
    ("forearm", "forearm", [0.0, -0.03, -0.18], [-90.0, 90.0, 0.0]),
    ("t1", "trunk", [-0.01, -0.05, 0.42], [0.0, 0.0, 0.0]),
    ("upper_arm_l", "upper_arm_l", [0.0, 0.05, -0.25], [90.0, 90.0, 0.0]),
    ("forearm_l", "forearm_l", [0.0, 0.03, -0.18], [90.0, 90.0, 0.0]),
    ("neck", "trunk", [0.02, 0.0, 0.52], [0.0, 0.0, 0.0]),
)
_WALK_BODIES = (
    # the forearms: elbows flexed 60 degrees, hanging from the upper arms' ends
    {
        "name": "forearm",
        "parent": "upper_arm",
        "position": [0.0, 0.0, -0.29],
        "orientation": [0.0, -60.0, 0.0],
    },
    {
        "name": "upper_arm_l",
        "parent": "trunk",
        "position": [0.05, 0.19, 0.49],
        "keyframes": [{"t": 0, "orientation": [0, 0, 5]}, {"t": 22, "orientation": [0, 0, 5]}],
        # the left arm swings in antiphase with the right one
        "periodic": [
            {
                "quantity": "orientation",
                "axis": 1,
                "amplitude": -15,
                "frequency_hz": 0.95,
                "phase": 0,
                "envelope": [2, 4, 22, 24],
            },
        ],
    },
    {
        "name": "forearm_l",
        "parent": "upper_arm_l",
        "position": [0.0, 0.0, -0.29],
        "orientation": [0.0, -60.0, 0.0],
    },
)


def walk_scenario(n_sensors: int) -> Scenario:
    """The built-in ``walk``: arm_walking with ``n_sensors`` (1..6) remote MTx."""
    if not 1 <= n_sensors <= len(_WALK_SENSORS):
        raise ValueError(f"scenario walk has 1..{len(_WALK_SENSORS)} remote MTx, not {n_sensors}")
    path = SCENARIO_DIR / "arm_walking.toml"
    text = path.read_text(encoding="utf-8")
    doc = tomllib.loads(text)
    doc["scenario"]["name"] = BUILTIN_WALK
    doc["scenario"]["description"] = f"walking at 1.2 m/s, {n_sensors} MTx on the arms and back"
    doc.pop("paper", None)
    doc["body"] = list(doc["body"]) + [copy.deepcopy(b) for b in _WALK_BODIES]
    doc["sensor"] = [
        {"name": name, "body": body, "position": list(pos), "orientation": list(ori), "did": 0x00300101 + i}
        for i, (name, body, pos, ori) in enumerate(_WALK_SENSORS[:n_sensors])
    ]
    return parse_scenario(doc, f"<built-in scenario {BUILTIN_WALK} from {path.name}>", text)


def rig_scenario(cfg: Config) -> Scenario:
    """The scenario the rig runs for ``cfg``; ConfigError (naming simulation.scenario) if it cannot."""
    sim = cfg.simulation
    n = len(cfg.devices.segments)
    try:
        if sim.scenario == BUILTIN_WALK and not (SCENARIO_DIR / f"{BUILTIN_WALK}.toml").is_file():
            if n > len(_WALK_SENSORS):
                raise ConfigError(
                    cfg.source,
                    "devices.segments",
                    f"{n} segments, but the simulated scenario walk carries at most {len(_WALK_SENSORS)} MTx",
                )
            scenario = walk_scenario(n)
        else:
            scenario = load_scenario(sim.scenario)
    except ScenarioError as exc:
        raise ConfigError(cfg.source, "simulation.scenario", str(exc)) from None
    if len(scenario.sensors) != n:
        raise ConfigError(
            cfg.source,
            "simulation.scenario",
            f"scenario {scenario.name!r} has {len(scenario.sensors)} remote MTx, devices.segments names {n}",
        )
    if cfg.devices.expected_mtx != n + 1:
        raise ConfigError(
            cfg.source,
            "devices.expected_mtx",
            f"{cfg.devices.expected_mtx}, but the simulated bus carries the source MTx and {n} segments",
        )
    if abs(scenario.schedule.rate_hz - cfg.devices.rate_hz) > 1e-9:
        raise ConfigError(
            cfg.source,
            "devices.rate_hz",
            f"{cfg.devices.rate_hz:g} Hz; scenario {scenario.name!r} is at {scenario.schedule.rate_hz:g} Hz",
        )
    return scenario


def rig_profile(cfg: Config) -> str:
    from tracker.simulation.profiles import PROFILES

    name = _PROFILE_ALIASES.get(cfg.simulation.profile, cfg.simulation.profile)
    if name not in PROFILES:
        raise ConfigError(
            cfg.source,
            "simulation.profile",
            f"unknown noise profile {cfg.simulation.profile!r} (known: {', '.join(sorted(PROFILES))})",
        )
    return name


def check_simulation(cfg: Config) -> None:
    """All the checks the rig makes of the configuration, without starting anything."""
    if cfg.simulated:
        rig_scenario(cfg)
        rig_profile(cfg)
        if cfg.simulation.seed < 0:
            raise ConfigError(cfg.source, "simulation.seed", f"{cfg.simulation.seed} must be >= 0")


@dataclass(frozen=True)
class SegmentTruth:
    position_m: np.ndarray  # (3,) sensor relative to the coil centre, in G (what Pose.position_m estimates)
    quat_global_sensor: np.ndarray  # (4,) w, x, y, z


class SimRig:
    """The simulated XM (with the configuration's MTx) and coil board, wired by the sync line."""

    def __init__(self, cfg: Config, *, realtime: bool = True, chunk_samples: int | None = None):
        """``chunk_samples``: how many samples the physics computes at a time (default: 1 s). Smaller
        chunks spread the compute while streaming, but cost more in all and draw a different noise
        realisation; a benchmark prepares the chunks before the stream instead
        (``self.source.prepare_ahead``, tracker.bench.daemon)."""
        check_simulation(cfg)
        self.cfg = cfg
        self.scenario = rig_scenario(cfg)
        self.profile = rig_profile(cfg)
        self.seed = cfg.simulation.seed
        self.realtime = realtime
        self.dids = (int(cfg.devices.source_did),) + tuple(int(d) for d in cfg.devices.segments)
        # config segment name -> the scenario sensor simulating it (bus order)
        self.sensor_of = {
            name: s.name for name, s in zip(cfg.devices.segments.values(), self.scenario.sensors, strict=True)
        }
        self._dir = Path(tempfile.mkdtemp(prefix="tracker-simrig-"))
        self.board = SimulatedCoilBoard(rise_tau_s=cfg.coil.rise_tau_s, link_path=self._dir / "coil")
        self.source = LiveSource(self.scenario, self.seed, self.profile, currents_at=self.board.currents_at,
                                 chunk_samples=chunk_samples)
        limit = None if cfg.simulation.loop else self.source.samples_per_loop
        self.xm = SimulatedXbusMaster(
            self.dids,
            self.source,
            baudrate=cfg.devices.baud,  # its line's rate, as a real XM's (config checks the bus fits)
            on_tick=self.board.on_sync_tick,
            realtime=realtime,
            max_samples=limit,
        )
        self._truth_sims: dict[int, object] = {}
        self.started = False

    # -- life cycle -------------------------------------------------------------------------------------
    async def start(self) -> SimRig:
        await self.board.start()
        await self.xm.start()
        self.started = True
        return self

    async def stop(self) -> None:
        if not self.started:
            return
        self.started = False
        for stop in (self.xm.stop, self.board.stop):
            try:
                await stop()
            except (OSError, RuntimeError, asyncio.CancelledError):
                pass
        for p in sorted(self._dir.glob("*"), reverse=True):
            p.unlink(missing_ok=True)
        self._dir.rmdir() if self._dir.exists() and not any(self._dir.iterdir()) else None

    async def __aenter__(self) -> SimRig:
        return await self.start()

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    @property
    def xm_url(self) -> str:
        """The URL the daemon opens for the XM (a stable symlink to the pty; pyserial as on hardware)."""
        return self.xm.url

    @property
    def coil_url(self) -> str:
        return f"pty://{self.board.path}"

    @property
    def finished(self) -> asyncio.Event:
        """Set when a non-looping scenario has streamed its last sample."""
        return self.xm.finished

    def metadata(self) -> dict:
        """What a recording of this rig says about the simulation (drivers/RECORDING_FORMAT.md names)."""
        sc = self.scenario
        return {
            "kind": "daemon-simulated",
            "scenario": sc.name,
            "seed": self.seed,
            "profile": self.profile,
            "loop": self.cfg.simulation.loop,
            "scenario_sensors": self.sensor_of,
        }

    def hemisphere(self) -> tuple[float, float, float]:
        """The hemisphere a user would configure for this mounting: the mean direction of the sensors
        from the coil centre at the start, in the source frame (a fix cannot tell q from -q)."""
        from tracker.simulation.generate import Simulator

        return Simulator(self.scenario, self.seed, self.profile, loop=0).hemisphere()

    # -- ground truth -----------------------------------------------------------------------------------
    def truth(self, index: int) -> dict[str, SegmentTruth]:
        """The true pose of every configured segment at XM sample ``index`` (the pose's ``index``)."""
        return rig_truth(self.scenario, self.seed, self.profile, self.sensor_of, index, self._truth_sims)


def rig_truth(
    scenario: Scenario,
    seed: int,
    profile: str,
    sensor_of: dict[str, str],
    index: int,
    cache: dict | None = None,
) -> dict[str, SegmentTruth]:
    """Ground truth at XM sample ``index`` of a looping live run: repetition ``index // L`` at its
    sample ``index % L`` (as tracker.simulation.live.LiveSource produces them)."""
    from tracker.simulation.generate import Simulator

    cache = {} if cache is None else cache
    n0 = Simulator(scenario, seed, profile, loop=0).n_samples if "L" not in cache else cache["L"]
    cache["L"] = n0
    loop, k = divmod(int(index), n0)
    sim = cache.get(loop)
    if sim is None:
        sim = cache[loop] = Simulator(scenario, seed, profile, loop=loop)
    t = np.array([k / sim.rate_hz])
    tr = sim.truth(t)
    src = tr["source"].position_m[0]
    out = {}
    for seg, name in sensor_of.items():
        q = tr[name].quat_wxyz[0]
        out[seg] = SegmentTruth(
            tr[name].position_m[0] - src, q / math.copysign(np.linalg.norm(q), q[0] or 1.0)
        )
    return out
