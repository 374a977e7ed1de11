"""How an emulated board is configured, without changing HIL's call shapes: a registry of boards
by identifier, each built from a `BoardSettings`.

    from sim_plant.hil_emulator import BoardSettings, register_board
    register_board("0", BoardSettings(backing="qarm4", clock="lockstep",
                                      faults=("unplug at=500",)))
    card = HIL(); card.open("qarm_usb", "0")      # the driver's code, unchanged

`HIL.open("qarm_usb", identifier)` takes the board registered under exactly that identifier
string; identifier "0" (the first arm on USB, the driver's default) is created with the default
`BoardSettings()` on first use when nobody registered it. Any other unregistered identifier (the
Quanser Interactive Labs URI "0@tcpip://localhost:18900?nagle='off'" included) is refused as a
board that is not there (QERR_BOARD_NOT_FOUND). The board object outlives open/close, as a
physical arm does (close and reopen: the arm is where it was); `register_board` replaces it.

Everything in `BoardSettings` can be given as plain values (`BoardSettings.from_mapping`, the
faults as strings) so that a driver node can build it from ROS parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from rbf_controller.core.validation import ConfigError, check_choice, check_int, check_real
from sim_plant.hil_emulator.channels import READ_CHANNELS

BACKINGS = ("single_link", "qarm4")
CLOCKS = ("realtime", "lockstep")
FAULT_KINDS = ("unplug", "stall", "drop", "corrupt", "hot")


@dataclass(frozen=True)
class Fault:
    """One scheduled fault: `kind` at sample `at_sample` (the sample index since task_start, 0 =
    the first sample) or at `at_time` [s] since task_start (sample ceil(at_time · frequency)).

    - unplug: from that sample on, every HIL call but close() and is_valid() raises HILError.
    - stall: that sample comes `delay` [s] late; the clock's schedule shifts by `delay` (one long
      period, then the normal period); the plant keeps moving meanwhile (round(delay / period)
      extra physics periods under the held command).
    - drop: `count` samples from that one are never delivered (the plant advances; the reader
      gets the next delivered sample, later).
    - corrupt: `channel` (analog 5-9 or any other read channel) reads `value` (NaN, inf or a
      huge number) in `count` samples from that one.
    - hot: `joint`'s (0-4) temperature jumps to `temperature` [°C]; it then cools by the thermal
      model (time constant `thermal_time_constant`).
    """

    kind: str
    at_sample: int | None = None
    at_time: float | None = None
    delay: float = 0.0
    count: int = 1
    channel: int = 0
    value: float = math.nan
    joint: int = 0
    temperature: float = 0.0

    def __post_init__(self) -> None:
        check_choice("fault kind", self.kind, FAULT_KINDS)
        if (self.at_sample is None) == (self.at_time is None):
            raise ConfigError(f"fault {self.kind}: give exactly one of at (a sample index) or time [s]")
        if self.at_sample is not None:
            object.__setattr__(self, "at_sample", check_int("fault at", self.at_sample, low=0))
        if self.at_time is not None:
            object.__setattr__(self, "at_time", check_real("fault time", self.at_time, low=0.0, high=1e6))
        object.__setattr__(self, "delay", check_real("fault delay", self.delay, low=0.0, high=60.0))
        object.__setattr__(self, "count", check_int("fault count", self.count, low=1, high=10**9))
        object.__setattr__(self, "joint", check_int("fault joint", self.joint, low=0, high=4))
        object.__setattr__(self, "temperature", check_real("fault temperature", self.temperature,
                                                           low=-273.15, high=1e4))
        if not isinstance(self.value, (int, float)):
            raise ConfigError(f"fault value = {self.value!r} is not a number (nan, inf and huge values allowed)")
        object.__setattr__(self, "value", float(self.value))
        if self.kind == "stall" and not self.delay > 0.0:
            raise ConfigError("fault stall: delay [s] must be > 0")
        if self.kind == "corrupt":
            if self.channel not in READ_CHANNELS:
                raise ConfigError(f"fault corrupt: channel {self.channel} is not a read channel; allowed: "
                                  "analog 5-9, other 1000-1004, 3000-3004, 10000-10004, 11000-11004")

    def sample_index(self, frequency: float) -> int:
        """The sample index this fault acts at, for a task sampling at `frequency` [Hz]."""
        if self.at_sample is not None:
            return self.at_sample
        return math.ceil(self.at_time * frequency - 1e-9)


_FAULT_KEYS = {"at": ("at_sample", int), "time": ("at_time", float), "delay": ("delay", float),
               "count": ("count", int), "channel": ("channel", int), "value": ("value", float),
               "joint": ("joint", int), "temperature": ("temperature", float)}


def parse_fault(text: str) -> Fault:
    """A fault from its plain form: the kind, then key=value words, e.g. "unplug at=500",
    "stall delay=0.05 time=1.0", "drop count=10 at=200", "corrupt channel=1001 value=nan at=300",
    "hot joint=1 temperature=90 time=2". Keys: at (sample), time [s], delay [s], count, channel,
    value, joint, temperature [°C]. ConfigError naming the word on anything else."""
    words = str(text).split()
    if not words:
        raise ConfigError("fault '': empty; allowed: '<kind> key=value ...', kind one of " + ", ".join(FAULT_KINDS))
    values = {}
    for word in words[1:]:
        key, sep, value = word.partition("=")
        if not sep or key not in _FAULT_KEYS:
            raise ConfigError(f"fault {text!r}: {word!r} is not key=value with a key among {', '.join(_FAULT_KEYS)}")
        name, kind = _FAULT_KEYS[key]
        try:
            values[name] = kind(value)
        except ValueError:
            raise ConfigError(f"fault {text!r}: {key} = {value!r} is not a {kind.__name__}") from None
    return Fault(words[0], **values)


@dataclass(frozen=True)
class BoardSettings:
    """One emulated qarm_usb board. Per-joint tuples are in the arm's order (base, shoulder,
    elbow, wrist); a scalar is given to every joint.

    backing: `single_link` (sim_plant.joint's simulated joint, config/plant.yaml, on
        `single_link_joint`; the other joints are ideal position servos, see hil.md) or
        `qarm4` (sim_plant.arm's MuJoCo twin, config/qarm4.yaml, all four joints physical).
    clock: `realtime` (absolute deadlines on time.monotonic_ns; task_read blocks until the next
        sample is due) or `lockstep` (each task_read advances the plant by one period, as fast as
        the caller asks).
    plant_file: the backing's parameter file (its `plant:` section); "" = the shipped one.
    plant: a PlantConfig (single_link) or ArmConfig (qarm4) given directly instead of the file.
    single_link_joint: the QArm joint the single link is (one of the arm's four names); "" = the
        plant config's joint_name.
    initial_position: [rad] where each joint is at power-up, at rest; None = the plant's home
        position (single_link: its home_position on its joint, 0 on the others).
    initial_gripper: the gripper's position at power-up (0.1 open ... 0.9 closed).
    stall_current: [A] the motor current at |PWM| = 1 (stall): current = torque / (torque_per_pwm /
        stall_current). 8.8 A: the shoulder servo's figure in config/plant.yaml.
    ambient_temperature [°C], temperature_rise [K/A²], thermal_time_constant [s]: the motors'
        first-order thermal model, T' = (ambient + temperature_rise · i² − T) / time constant
        (ASSUMED values: 2 K/A² gives +155 K at a sustained stall current, 60 s).
    servo_bandwidth_hz, servo_damping_ratio, servo_integral_ratio: the position servo of a
        physical joint in position mode (PID on the profiled command; see hil.md).
    faults: scheduled faults (`Fault`, or their plain strings, see `parse_fault`).
    """

    backing: str = "single_link"
    clock: str = "realtime"
    plant_file: str = ""
    plant: object = None
    single_link_joint: str = ""
    initial_position: tuple | None = None
    initial_gripper: float = 0.1
    stall_current: tuple = (8.8, 8.8, 8.8, 8.8)
    ambient_temperature: float = 25.0
    temperature_rise: float = 2.0
    thermal_time_constant: float = 60.0
    servo_bandwidth_hz: float = 10.0
    servo_damping_ratio: float = 1.0
    servo_integral_ratio: float = 0.2
    faults: tuple = field(default_factory=tuple)

    def __post_init__(self) -> None:
        check_choice("backing", self.backing, BACKINGS)
        check_choice("clock", self.clock, CLOCKS)
        if not isinstance(self.plant_file, str):
            raise ConfigError(f"plant_file = {self.plant_file!r} is not a path")
        if self.initial_position is not None:
            object.__setattr__(self, "initial_position", _per_joint("initial_position", self.initial_position,
                                                                    low=-1e3, high=1e3))
        object.__setattr__(self, "stall_current", _per_joint("stall_current", self.stall_current, low=1e-3, high=1e3))
        for name, low, high in (("initial_gripper", 0.0, 1.0), ("ambient_temperature", -100.0, 200.0),
                                ("temperature_rise", 0.0, 1e4), ("thermal_time_constant", 1e-3, 1e6),
                                ("servo_bandwidth_hz", 0.01, 1e3), ("servo_damping_ratio", 0.01, 100.0),
                                ("servo_integral_ratio", 0.0, 10.0)):
            object.__setattr__(self, name, check_real(name, getattr(self, name), low=low, high=high))
        faults = self.faults
        if isinstance(faults, (str, Fault)):
            faults = (faults,)
        object.__setattr__(self, "faults", tuple(f if isinstance(f, Fault) else parse_fault(f) for f in faults))

    @classmethod
    def from_mapping(cls, values: dict) -> "BoardSettings":
        """From plain values (e.g. ROS parameters): names as the fields, faults as strings; an
        empty initial_position list means None. ConfigError on an unknown name."""
        known = {f.name for f in fields(cls)} - {"plant"}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"emulator settings {unknown} unknown; allowed: {', '.join(sorted(known))}")
        values = dict(values)
        if "initial_position" in values and not values["initial_position"] and values["initial_position"] is not None:
            values["initial_position"] = None
        return cls(**values)


def _per_joint(name: str, value, *, low: float, high: float) -> tuple:
    if isinstance(value, (int, float)):
        value = (value,) * 4
    value = tuple(value)
    if len(value) != 4:
        raise ConfigError(f"{name} = {list(value)}: {len(value)} values; allowed: 4 (base, shoulder, elbow, wrist)")
    return tuple(check_real(f"{name}[{i}]", v, low=low, high=high) for i, v in enumerate(value))


# The boards of this process, by identifier (see the module docstring).
_BOARDS: dict = {}


def register_board(identifier: str, settings: BoardSettings | None = None):
    """Create (or replace) the emulated board `identifier` from `settings` (default
    `BoardSettings()`); returns it (`EmulatedBoard`: its fault calls, state and counters)."""
    from sim_plant.hil_emulator.board import EmulatedBoard

    if not isinstance(identifier, str) or not identifier:
        raise ConfigError(f"board identifier = {identifier!r}; allowed: a non-empty string such as '0'")
    board = EmulatedBoard(settings if settings is not None else BoardSettings())
    _BOARDS[identifier] = board
    return board


def get_board(identifier: str):
    """The emulated board registered as `identifier` (the default board "0" is created on first
    use); None for any other identifier nobody registered."""
    if identifier not in _BOARDS and identifier == "0":
        register_board("0")
    return _BOARDS.get(identifier)


def forget_boards() -> None:
    """Remove every registered board (tests: each starts from power-up)."""
    _BOARDS.clear()
