"""The daemon's configuration: one TOML file, validated into frozen dataclasses before any device opens.

Why strict: a typo in a key (``baudrate`` for ``baud``) silently falling back to a default is the
worst kind of configuration bug on a body-worn PC nobody watches. Every unknown key, wrong type or
inconsistent pair of values stops the daemon with ONE line naming the file, the dotted key and the
problem, and exit status 78 (EX_CONFIG), which the systemd unit excludes from restarts.

The generic part, :func:`from_table`, maps any TOML table onto any dataclass by its field names and
type hints, so other modules' option dataclasses (the fusion filter's, the magnetic solver's) load
with the same checks and messages without code of their own.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path, PurePath
from typing import Any, Literal

from drivers.samples import COIL_NAMES, PulseSchedule
from drivers.transport import SERIAL_STOP_BITS, TransportError, serial_line, with_default_baud
from firmware_protocol.xbus import XM_MAX_PAYLOAD
from firmware_protocol.xbus_messages import BAUD_CODES, XMLayout, wire_bits_per_s, xm_baud_needed
from tracker.endpoints import endpoint_problem
from tracker.orientation import UNDER_COILS, OrientationOptions

EX_CONFIG = 78  # sysexits.h: configuration error; systemd's RestartPreventExitStatus=78
EMBEDDED_DEFAULT = "<embedded default>"


class ConfigError(ValueError):
    """An invalid configuration: ``file: dotted.key: what is wrong``; exit status 78."""

    exit_status = EX_CONFIG

    def __init__(self, file: str, key: str, problem: str):
        self.file, self.key, self.problem = str(file), key, problem
        super().__init__(f"{self.file}: {key}: {problem}" if key else f"{self.file}: {problem}")


# ----------------------------------------------------------------------------------------------------
# The generic loader
# ----------------------------------------------------------------------------------------------------

_TYPE_WORDS = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}


def _describe(value: Any) -> str:
    """How a TOML value reads in an error message: strings quoted, tables and arrays by kind."""
    if isinstance(value, str):
        return '"' + value + '"' if len(value) <= 40 else '"' + value[:37] + '..."'
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return f"an array of {len(value)}"
    return repr(value)


def _join(prefix: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{prefix}[{key}]"
    return f"{prefix}.{key}" if prefix else key


def _convert(hint: Any, value: Any, *, file: str, key: str) -> Any:
    """Convert one TOML value to the type ``hint``, or raise ConfigError naming ``key``."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)

    def bad(expected: str) -> ConfigError:
        return ConfigError(file, key, f"expected {expected}, got {_describe(value)}")

    if hint is Any:
        return value
    if origin is typing.Union or origin is types.UnionType:
        # Optional[X]: TOML has no null, so None only ever comes from a default; try each member.
        members = [a for a in args if a is not type(None)]
        errors = []
        for member in members:
            try:
                return _convert(member, value, file=file, key=key)
            except ConfigError as exc:
                errors.append(exc)
        if len(errors) == 1:
            raise errors[0]
        raise bad(" or ".join(_expected_word(m) for m in members))
    if origin is Literal:
        if value in args and type(value) in {type(a) for a in args}:
            return value
        raise ConfigError(
            file, key, f"expected one of {', '.join(_describe(a) for a in args)}, got {_describe(value)}"
        )
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise bad("true or false")
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise bad("an integer")
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(value):
                raise ConfigError(file, key, f"expected a finite number, got {value!r}")
            return float(value)
        raise bad("a number")
    if hint is str:
        if isinstance(value, str):
            return value
        raise bad("a string")
    if isinstance(hint, type) and issubclass(hint, PurePath):
        if isinstance(value, str) and value:
            return hint(value)
        raise bad("a path (a non-empty string)")
    if isinstance(hint, type) and hasattr(hint, "from_config"):
        # a type that parses itself (e.g. DeviceId from "00300101"): it raises ValueError on bad input
        try:
            return hint.from_config(value)
        except (ValueError, TypeError) as exc:
            raise ConfigError(file, key, str(exc)) from None
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        for member in hint:
            if value == member.value or (isinstance(value, str) and value.lower() == member.name.lower()):
                return member
        names = ", ".join(_describe(m.name.lower()) for m in hint)
        raise ConfigError(file, key, f"expected one of {names}, got {_describe(value)}")
    if origin is tuple:
        if not isinstance(value, list):
            raise bad("an array")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, file=file, key=_join(key, i)) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(file, key, f"expected an array of {len(args)}, got {_describe(value)}")
        pairs = enumerate(zip(args, value, strict=True))
        return tuple(_convert(a, v, file=file, key=_join(key, i)) for i, (a, v) in pairs)
    if origin is list:
        if not isinstance(value, list):
            raise bad("an array")
        return [_convert(args[0], v, file=file, key=_join(key, i)) for i, v in enumerate(value)]
    if origin is dict or hint is dict:
        if not isinstance(value, dict):
            raise bad("a table")
        k_hint, v_hint = args if args else (str, Any)
        out = {}
        for k, v in value.items():
            ck = _convert(k_hint, k, file=file, key=_join(key, k))
            if ck in out:
                raise ConfigError(file, _join(key, k), "duplicate key (the same value written twice)")
            out[ck] = _convert(v_hint, v, file=file, key=_join(key, k))
        return out
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise bad("a table")
        return from_table(hint, value, file=file, key_prefix=key)
    raise TypeError(f"{key}: the configuration loader does not support the type {hint!r}")


def _expected_word(hint: Any) -> str:
    if hint in _TYPE_WORDS:
        return _TYPE_WORDS[hint]
    if dataclasses.is_dataclass(hint) or typing.get_origin(hint) is dict:
        return "a table"
    if typing.get_origin(hint) in (list, tuple):
        return "an array"
    return getattr(hint, "__name__", str(hint))


def from_table(cls: type, table: dict, *, file: str, key_prefix: str = "", base: Any = None) -> Any:
    """Build dataclass ``cls`` from TOML ``table``: keys are field names, values checked by type hint.

    Unknown keys and wrong types raise ConfigError naming ``file`` and the dotted key; missing keys
    take the field's default (a field without default is required), or ``base``'s value when a base
    instance is given. A ValueError raised by the dataclass's own ``__post_init__`` becomes a
    ConfigError on ``key_prefix``.
    """
    if not isinstance(table, dict):
        raise ConfigError(file, key_prefix, f"expected a table, got {_describe(table)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    kwargs = {}
    for key, value in table.items():
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(file, _join(key_prefix, key), f"unknown key (known keys: {known})")
        f = fields[key]
        if (dataclasses.is_dataclass(hints[key]) and isinstance(value, dict)
                and f.default_factory is not dataclasses.MISSING):
            # a section given in part is laid over the section's own default (Config.orientation's is
            # the tracker's UNDER_COILS, not OrientationOptions()), not over its class's defaults
            kwargs[key] = from_table(hints[key], value, file=file, key_prefix=_join(key_prefix, key),
                                     base=f.default_factory())
        elif value == math.inf and isinstance(value, float) and f.default == math.inf:
            kwargs[key] = value  # "inf: off", where the option's own default is inf
        else:
            kwargs[key] = _convert(hints[key], value, file=file, key=_join(key_prefix, key))
    for name, f in fields.items():
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if name not in kwargs and required and base is None:
            raise ConfigError(file, _join(key_prefix, name), "missing (this key is required)")
    try:
        obj = cls(**kwargs) if base is None else dataclasses.replace(base, **kwargs)
        if callable(getattr(obj, "validate", None)):  # option classes that check themselves on demand
            obj.validate()
        return obj
    except (ValueError, TypeError) as exc:
        # a check that names its field first ("rate_hz -120 must be ...") points at that key
        text = str(exc)
        first = re.match(r"\w+", text)
        key = _join(key_prefix, first.group()) if first and first.group() in fields else key_prefix
        raise ConfigError(file, key, text) from None


def to_table(obj: Any) -> Any:
    """The inverse of :func:`from_table`: plain TOML-able values (dicts, lists, scalars)."""
    if hasattr(obj, "to_config"):
        return obj.to_config()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_table(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, enum.Enum):
        return obj.name.lower()
    if isinstance(obj, PurePath):
        return str(obj)
    if isinstance(obj, dict):
        return {str(to_table(k)): to_table(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_table(v) for v in obj]
    return obj


# ----------------------------------------------------------------------------------------------------
# The daemon's sections
# ----------------------------------------------------------------------------------------------------


class DeviceId(int):
    """An MTx device ID, written as on the sensor's label: 8 hex digits ("00300101") or 0x00300101."""

    @classmethod
    def from_config(cls, value: Any) -> DeviceId:
        if isinstance(value, bool):
            raise ValueError(f"expected a device ID (8 hex digits), got {_describe(value)}")
        if isinstance(value, int):
            did = value
        elif isinstance(value, str) and re.fullmatch(r"(0[xX])?[0-9A-Fa-f]{1,8}", value.strip()):
            did = int(value.strip(), 16)
        else:
            raise ValueError(f'expected a device ID (8 hex digits like "00300101"), got {_describe(value)}')
        if not 0 < did <= 0xFFFFFFFF:
            raise ValueError(f"device ID {did:#x} is outside 1..0xFFFFFFFF")
        return cls(did)

    def __str__(self) -> str:
        return f"{int(self):08X}"

    __repr__ = __str__

    def to_config(self) -> str:
        return str(self)


# A zenoh key chunk we generate keys from: no wildcards, no separators, no verbatim/DSL characters.
_CHUNK = re.compile(r"[A-Za-z0-9_\-.]+")
RESERVED_SEGMENTS = ("source", "status", "config", "devices", "alive")


def check_key_chunk(what: str, text: str) -> None:
    if not _CHUNK.fullmatch(text):
        raise ValueError(
            f"{what} {text!r} must be letters, digits, '_', '-' or '.' (it becomes a zenoh key chunk)"
        )


_RFCOMM = re.compile(r"rfcomm://([0-9A-Fa-f]{2}:){5}[0-9A-Fa-f]{2}([?].*)?")


def _check_transport(url: str) -> None:
    if not re.fullmatch(r"[a-z][a-z0-9+]*://.*", url):
        raise ValueError(
            f"transport {url!r} is not a URL like sim://, serial:///dev/ttyUSB0 or usb://1209:c011"
        )
    if url.startswith("rfcomm://") and not _RFCOMM.fullmatch(url):
        # the documented example was rfcomm:///dev/rfcomm0 until 2026-12-24, and it failed to open
        raise ValueError(
            f"transport {url!r}: rfcomm:// takes a Bluetooth address (rfcomm://AA:BB:CC:DD:EE:FF?channel=1); "
            "a port bound with `rfcomm bind` is a tty: serial:///dev/rfcomm0"
        )


def xm_line(d: DevicesConfig) -> tuple[float, int, int] | None:
    """(bit/s the bus of ``d`` sends, the line's baud, its stop bits) of the Xbus Master's serial
    line, or None where the URL sets no UART rate (pty://, tcp://, rfcomm://, a Bluetooth tty). The
    simulated XM's line runs at ``baud`` (tracker.simrig). ValueError for a malformed URL option."""
    if d.transport.startswith("sim://"):
        line: tuple[int, int] | None = (d.baud, SERIAL_STOP_BITS)
    else:
        try:
            line = serial_line(with_default_baud(d.transport, d.baud))
        except TransportError as exc:
            raise ValueError(f"transport {d.transport!r}: {exc}") from None
    if line is None:
        return None
    baud, stop_bits = line
    return wire_bits_per_s(XMLayout.uniform(d.expected_mtx).size, d.rate_hz, stop_bits), baud, stop_bits


def _check_xm_line(d: DevicesConfig) -> None:
    """Refuse a bus the Xbus Master cannot send: its MTData of ``expected_mtx`` calibrated blocks over
    the payload limit (error 26), or more bits per second than its line's rate carries (the factory
    115200 holds two MTx at 120 Hz, not four: 199 kbit/s). A pty passes bytes at any rate, so before
    this check a simulated rig ran what the hardware could not."""
    n, rate = d.expected_mtx, d.rate_hz
    size = XMLayout.uniform(n).size  # what the driver asks of every MTx: calibrated acc, gyr, mag
    if size > XM_MAX_PAYLOAD:
        raise ValueError(f"expected_mtx {n}: the MTData of {n} MTx is {size} bytes, over the Xbus "
                         f"Master's limit of {XM_MAX_PAYLOAD} (error 26): at most 7 MTx on one XM")
    line = xm_line(d)
    if line is None:
        return
    need, baud, stop_bits = line
    if need > baud:
        enough = xm_baud_needed(n, rate, stop_bits)
        # the key that sets the rate first, so the error names it: the URL's ?baud= wins over baud
        where = f"transport {d.transport!r} at {baud} baud" if "baud=" in d.transport else f"baud {baud}"
        raise ValueError(
            f"{where}: {n} MTx at {rate:g} Hz send {need / 1000:.0f} kbit/s ({size + 5}-byte "
            f"frames, 8N{stop_bits}), more than {baud} baud carries; "
            + (f"set the XM to {enough} or faster (tracker probe --set-baud {enough}) and here" if enough
               else "lower rate_hz"))


@dataclass(frozen=True, slots=True)
class DevicesConfig:
    """The Xbus Master and its MTx: which DID is on the source and which segment each other one is on."""

    transport: str = "sim://"  # sim://, serial:///dev/ttyUSB0, rfcomm://AA:BB:..., tcp://host:port, ...
    baud: int = 115200
    expected_mtx: int = 2  # MTx on the bus, the source's included
    source_did: DeviceId = DeviceId(0x00300100)
    segments: dict[DeviceId, str] = field(default_factory=lambda: {DeviceId(0x00300101): "upper_arm"})
    rate_hz: float = 120.0

    def __post_init__(self):
        _check_transport(self.transport)
        if self.baud not in BAUD_CODES:
            raise ValueError(f"baud {self.baud} is not one the Xbus Master supports (9600..921600)")
        if not 0 < self.rate_hz <= 512:
            raise ValueError(f"rate_hz {self.rate_hz:g} must be in (0, 512]")
        if not 1 <= self.expected_mtx <= 32:
            raise ValueError(f"expected_mtx {self.expected_mtx} must be in 1..32")
        if not self.segments:
            raise ValueError("segments is empty: name the segment of at least one remote MTx")
        names = list(self.segments.values())
        for name in names:
            check_key_chunk("segment name", name)
            if name in RESERVED_SEGMENTS:
                raise ValueError(f"segment name {name!r} is reserved (it is a key of its own)")
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"segment names {dup} appear twice: each MTx needs its own")
        if self.source_did in self.segments:
            raise ValueError(f"source_did {self.source_did} is also listed in segments: it is the source")
        if len(self.segments) + 1 > self.expected_mtx:
            raise ValueError(
                f"expected_mtx {self.expected_mtx} is less than the source plus {len(self.segments)} segments"
            )
        _check_xm_line(self)


@dataclass(frozen=True, slots=True)
class ScheduleConfig:
    """The pulse schedule sent to the coil board; see drivers.samples.PulseSchedule."""

    pulse_s: float = 0.060
    gap_s: float = 0.040
    period_s: float = 0.600
    order: tuple[Literal["X", "Y", "Z"], ...] = ("X", "Y", "Z")
    current_a: tuple[float, float, float] = (1.5, 1.5, 1.5)

    def __post_init__(self):
        if any(not 0.0 <= c <= 1.5 for c in self.current_a):
            raise ValueError(f"current_a {list(self.current_a)} must be within 0..1.5 A (the coils' limit)")
        if len(set(self.order)) != len(self.order):
            raise ValueError(f"order {list(self.order)} fires a coil twice per cycle")

    def to_schedule(self, rate_hz: float) -> PulseSchedule:
        return PulseSchedule(
            rate_hz=rate_hz,
            pulse_s=self.pulse_s,
            gap_s=self.gap_s,
            period_s=self.period_s,
            order=tuple(COIL_NAMES.index(c) for c in self.order),
            current_a=self.current_a,
        )


@dataclass(frozen=True, slots=True)
class CoilConfig:
    """The coil driver board: where it is, what it fires, how long it may go without hearing from us."""

    transport: str = "sim://"  # sim://, usb://1209:c011, serial:///dev/ttyACM0, ...
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    rise_tau_s: float = 0.5e-3  # the coils' L/R time constant
    calibration_file: str | None = None  # coil moments and misalignment; relative to the config file
    keepalive_s: float = 1.0  # the board switches the coils off when it hears nothing for this long

    def __post_init__(self):
        _check_transport(self.transport)
        if not 0.0 <= self.rise_tau_s < 0.01:
            raise ValueError(f"rise_tau_s {self.rise_tau_s:g} must be in [0, 0.01) s")
        if not 0.05 <= self.keepalive_s <= 60.0:
            raise ValueError(f"keepalive_s {self.keepalive_s:g} must be within 0.05..60 s")



@dataclass(frozen=True, slots=True)
class ZenohConfig:
    """The zenoh session and the keys ``<prefix>/<subject>/<segment>/pose`` we publish on."""

    mode: Literal["router", "peer", "client"] = "router"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    prefix: str = "wearable"
    subject: str = "demo"
    payload: Literal["json", "cdr", "both"] = "json"
    multicast_scouting: bool = False
    frame_id: str = "wearable_source"  # CDR header frame_id: source-centred, axes of the global frame
    stamp_offset_ns: int = 0  # CDR header stamp = sample-clock time + this (e.g. the run's epoch)

    def __post_init__(self):
        if not self.prefix or any(not _CHUNK.fullmatch(c) for c in self.prefix.split("/")):
            raise ValueError(f"prefix {self.prefix!r} must be '/'-separated chunks of letters, digits, _ - .")
        check_key_chunk("subject", self.subject)
        for what, endpoints in (("listen", self.listen), ("connect", self.connect)):
            for ep in endpoints:
                problem = endpoint_problem(ep)
                if problem is not None:
                    raise ValueError(f"{what} endpoint {ep!r} {problem}")
        if self.mode == "client" and not self.connect:
            raise ValueError("mode client needs at least one connect endpoint (a router to talk to)")
        if self.mode == "client" and self.listen:
            raise ValueError("mode client cannot listen: set listen = [] or use mode router or peer")


@dataclass(frozen=True, slots=True)
class RecordingConfig:
    enabled: bool = False
    directory: str = "recordings"  # relative to the config file; the unit's StateDirectory on hardware
    rotate_mb: float = 256.0
    include_poses: bool = True

    def __post_init__(self):
        if not 1.0 <= self.rotate_mb <= 1e6:
            raise ValueError(f"rotate_mb {self.rotate_mb:g} must be within 1..1e6 MB")


@dataclass(frozen=True, slots=True)
class LoggingConfig:
    level: Literal["debug", "info", "warning", "error"] = "info"
    format: Literal["auto", "console", "json"] = "auto"  # auto: pretty on a terminal, JSON lines otherwise


@dataclass(frozen=True, slots=True)
class SimulationConfig:
    """Used only when devices are simulated (sim://): what the simulated body does."""

    scenario: str = "arm_abduction"  # a name in tracker/simulation/scenarios or a path (relative to the file)
    seed: int = 0
    profile: str = "paper"  # noise profile of the simulated MTx: paper, datasheet, noiseless
    loop: bool = True


@dataclass(frozen=True, slots=True)
class TrackingConfig:
    """How samples become poses: the fusion method and the geometry the tracker must be told."""

    method: str = "tight-still"  # a name of tracker.pipeline.METHODS (paper, loose-plus, tight, ...)
    # the source MTx's position from the coil centre, in the coil (source) frame, m
    source_imu_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.07)
    # Also publish a smoothed pose stream (<segment>/pose/smoothed): the RTS smoother run live, each
    # pose this many seconds of future seen (plus tracker.smoothing's 0.5 s horizon and 0.1 s
    # chunks: about lag + 0.6 s behind the causal poses). About half the causal position error at
    # 0.3 s (README), at about twice the pipeline's CPU per segment. Absent: off.
    smoothed_lag_s: float | None = None

    def validate(self) -> None:
        from tracker.pipeline import METHODS

        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}: choose one of {', '.join(METHODS)}")
        lag = self.smoothed_lag_s
        if lag is not None and not (isinstance(lag, (int, float)) and 0 <= lag <= 10):
            raise ValueError(f"smoothed_lag_s must lie in [0, 10] s, got {lag!r}")


try:  # the fusion and magnetic engineers' option dataclasses, when they are in the tree
    from tracker.fusion.options import FilterOptions
except ImportError:  # pragma: no cover - depends on the state of the tree
    FilterOptions = dict[str, Any]  # type: ignore[misc]
try:
    from tracker.magnetic.options import MagneticOptions
except ImportError:  # pragma: no cover
    MagneticOptions = dict[str, Any]  # type: ignore[misc]


def _default_of(hint: Any) -> Any:
    return {} if typing.get_origin(hint) is dict else hint()


@dataclass(frozen=True)
class Config:
    """The whole file. ``source`` names where it came from (a path or the embedded default)."""

    devices: DevicesConfig = field(default_factory=DevicesConfig)
    coil: CoilConfig = field(default_factory=CoilConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    filter: FilterOptions = field(default_factory=lambda: _default_of(FilterOptions))
    magnetic: MagneticOptions = field(default_factory=lambda: _default_of(MagneticOptions))
    orientation: OrientationOptions = field(default_factory=lambda: UNDER_COILS)
    source: str = field(default=EMBEDDED_DEFAULT, compare=False)

    @property
    def simulated(self) -> bool:
        return self.devices.transport.startswith("sim:") or self.coil.transport.startswith("sim:")

    @property
    def schedule(self) -> PulseSchedule:
        return self.coil.schedule.to_schedule(self.devices.rate_hz)

    @property
    def segment_names(self) -> tuple[str, ...]:
        return tuple(self.devices.segments.values())


_SECTIONS = tuple(f.name for f in dataclasses.fields(Config) if f.name != "source")


def _cross_check(cfg: Config, file: str) -> None:
    """Checks across sections (each section checked its own fields already)."""
    try:
        cfg.schedule.validate()
        cfg.schedule.slot_samples  # noqa: B018 - raises when the slot is not whole samples
    except ValueError as exc:
        raise ConfigError(file, "coil.schedule", f"{exc} (rate from devices.rate_hz)") from None
    if cfg.filter.store_history:
        raise ConfigError(file, "filter.store_history", "not for the daemon's filters (they are snapshotted "
                          "at every sample; the smoothed stream, [tracking] smoothed_lag_s, keeps its own)")
    if cfg.coil.keepalive_s < 2.0 / cfg.devices.rate_hz:
        raise ConfigError(file, "coil.keepalive_s", "shorter than two sample periods")
    cal = cfg.coil.calibration_file
    if cal is not None and not Path(cal).is_file():
        raise ConfigError(file, "coil.calibration_file", f"no such file: {cal}")
    if cfg.simulated:
        _check_simulation(cfg, file)
    sim_dev, sim_coil = cfg.devices.transport.startswith("sim:"), cfg.coil.transport.startswith("sim:")
    if sim_dev != sim_coil:
        raise ConfigError(
            file,
            "coil.transport",
            "simulated and real devices cannot be mixed (devices.transport and coil.transport must both "
            "be sim:// or both real)",
        )


def _check_simulation(cfg: Config, file: str) -> None:
    try:
        from tracker.simulation.profiles import PROFILES
        from tracker.simulation.scenario import find_scenario
    except ImportError:  # pragma: no cover - the simulation is part of the tree
        return
    try:
        find_scenario(cfg.simulation.scenario)
    except (ValueError, OSError) as exc:
        raise ConfigError(file, "simulation.scenario", str(exc)) from None
    if cfg.simulation.profile not in PROFILES:
        raise ConfigError(
            file, "simulation.profile", f"unknown noise profile {cfg.simulation.profile!r}: choose one of "
            f"{', '.join(PROFILES)}",
        )  # fmt: skip


def _resolve(path: str, base: Path | None) -> str:
    p = Path(path).expanduser()
    return str(p if p.is_absolute() or base is None else (base / p))


def config_from_dict(table: dict, *, file: str = EMBEDDED_DEFAULT, base_dir: Path | None = None) -> Config:
    """Validate a parsed TOML document; relative paths are taken relative to ``base_dir``."""
    sections = {}
    for name, value in table.items():
        if name not in _SECTIONS:
            raise ConfigError(file, name, f"unknown section (known sections: {', '.join(_SECTIONS)})")
        sections[name] = value
    cfg = from_table(Config, sections, file=file)
    coil = cfg.coil
    if coil.calibration_file is not None:
        coil = dataclasses.replace(coil, calibration_file=_resolve(coil.calibration_file, base_dir))
    rec = dataclasses.replace(cfg.recording, directory=_resolve(cfg.recording.directory, base_dir))
    sim = cfg.simulation
    if sim.scenario.endswith(".toml") or "/" in sim.scenario:  # a file, not a name in the library
        sim = dataclasses.replace(sim, scenario=_resolve(sim.scenario, base_dir))
    cfg = dataclasses.replace(cfg, coil=coil, recording=rec, simulation=sim, source=file)
    cfg = _derive_magnetic(cfg, sections.get("magnetic", {}), file)
    _cross_check(cfg, file)
    return cfg


# MagneticOptions fields that repeat a value of another section: taken from there unless given, and
# refused when given differently (one physical quantity, one place).
_MAGNETIC_FROM = {
    "rate_hz": ("devices.rate_hz", lambda c: c.devices.rate_hz),
    "coil_rise_tau_s": ("coil.rise_tau_s", lambda c: c.coil.rise_tau_s),
    "nominal_current_a": ("coil.schedule.current_a", lambda c: c.coil.schedule.current_a),
    "calibration_file": (
        "coil.calibration_file",
        lambda c: None if c.coil.calibration_file is None else Path(c.coil.calibration_file),
    ),
}


def _derive_magnetic(cfg: Config, given: dict, file: str) -> Config:
    mag = cfg.magnetic
    if not dataclasses.is_dataclass(mag):
        return cfg
    names = {f.name for f in dataclasses.fields(mag)}
    updates = {}
    for name, (other, get) in _MAGNETIC_FROM.items():
        if name not in names:
            continue
        value = get(cfg)
        if name in given:
            if getattr(mag, name) != value:
                raise ConfigError(
                    file, f"magnetic.{name}",
                    f"{to_table(getattr(mag, name))!r} differs from {other} = {to_table(value)!r}: "
                    f"set it once, in {other}",
                )  # fmt: skip
        else:
            updates[name] = value
    return dataclasses.replace(cfg, magnetic=dataclasses.replace(mag, **updates)) if updates else cfg


def default_text() -> str:
    """The embedded default (tracker/default_config.toml, a copy of config/default.toml)."""
    return resources.files("tracker").joinpath("default_config.toml").read_text(encoding="utf-8")


def load_config(path: str | Path | None = None) -> Config:
    """Load and validate ``path``, or the embedded default when ``path`` is None."""
    if path is None:
        return loads(default_text(), file=EMBEDDED_DEFAULT, base_dir=None)
    file = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(file, "", f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(file, "", f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    return loads(text, file=file, base_dir=Path(path).resolve().parent)


def loads(text: str, *, file: str = EMBEDDED_DEFAULT, base_dir: Path | None = None) -> Config:
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(file, "", f"invalid TOML: {exc}") from None
    return config_from_dict(table, file=file, base_dir=base_dir)


# ----------------------------------------------------------------------------------------------------
# Writing it back (tracker config --dump, the config queryable)
# ----------------------------------------------------------------------------------------------------


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return repr(int(v))
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        # JSON string escapes are a subset of TOML basic-string escapes
        import json

        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_\-]+", k) else _toml_value(k)


def _toml_table(name: str, table: dict, out: list[str]) -> None:
    scalars = {k: v for k, v in table.items() if not isinstance(v, dict) and v is not None}
    tables = {k: v for k, v in table.items() if isinstance(v, dict)}
    out.append(f"[{name}]")
    out.extend(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in scalars.items())
    out.append("")
    for k, v in tables.items():
        _toml_table(f"{name}.{_toml_key(k)}", v, out)


def config_to_dict(cfg: Config) -> dict:
    """The configuration as plain values (DIDs as 8 hex digits), None entries left out."""

    def strip(v):
        if isinstance(v, dict):
            return {k: strip(x) for k, x in v.items() if x is not None}
        return v

    out = strip({name: to_table(getattr(cfg, name)) for name in _SECTIONS})
    for name in _MAGNETIC_FROM:  # derived from the other sections: written there only
        out["magnetic"].pop(name, None)
    return out


def dumps(cfg: Config) -> str:
    """The effective configuration as TOML that :func:`loads` reads back to an equal Config."""
    out = [f"# effective configuration, from {cfg.source}", ""]
    for name, table in config_to_dict(cfg).items():
        _toml_table(name, table, out)
    return "\n".join(out).rstrip() + "\n"
