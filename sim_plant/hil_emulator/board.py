"""One emulated qarm_usb board: the plant behind it, its joint modes and commands, the task clock,
the task buffer and the faults. `hil.HIL` checks the call shapes and calls this.

Time. A task samples at t_k = t_0 + k · period (+ the delays of stalls so far), k = 0, 1, ...;
sample 0 is the plant at task_start, sample k ≥ 1 the plant after one more period under the
commands held since the previous sample (the last values written). Realtime: t_0 is
time.monotonic_ns() at task_start; the board is passive (no thread): each call first acquires
every sample whose time has passed (catch-up), so a sample always uses the commands written
before its time, and task_read sleeps until the next sample's absolute deadline. Lock-step: t is
virtual (t_0 = 0) and task_read acquires the samples it needs at once. Without a running task the
plant does not move (an immediate read returns the plant as it is).

The task buffer holds samples_in_buffer samples. A late reader (realtime) finds the samples that
came meanwhile waiting and gets them oldest first without blocking; when more came than the
buffer holds: OVERWRITE_ON_OVERFLOW drops the oldest (task_read then returns the oldest of the
newest samples_in_buffer, and task_get_buffer_overflows counts each lost sample),
DISCARD_ON_OVERFLOW drops the new ones, and ERROR_ON_OVERFLOW (the card's default) makes the next
task_read raise QERR_BUFFER_OVERFLOW.
"""

from __future__ import annotations

import math
import time
from collections import deque

import numpy as np

from sim_plant.hil_emulator import channels as ch
from sim_plant.hil_emulator.backing import POSITION_MODE, PWM_MODE, Profile, build_backing
from sim_plant.hil_emulator.enumerations import BufferOverflowMode
from sim_plant.hil_emulator.errors import (
    QERR_BOARD_NOT_FOUND, QERR_BUFFER_OVERFLOW, QERR_INVALID_ARGUMENT, QERR_NOT_SUPPORTED, HILError)
from sim_plant.hil_emulator.settings import BoardSettings

INFINITE_SAMPLES = 2**32 - 1  # task_start's num_samples for "until task_stop" (Quanser's examples)


class Task:
    """A reader task (the handle `task_create_reader` returns). Its fields are the emulator's."""

    def __init__(self, board: "EmulatedBoard", samples_in_buffer: int, analog, other) -> None:
        self.board = board
        self.samples_in_buffer = samples_in_buffer
        self.analog_channels, self.other_channels = tuple(analog), tuple(other)
        self._pick = np.array([ch.SAMPLE_INDEX[c] for c in self.analog_channels + self.other_channels], dtype=np.intp)
        # The task reads all 25 channels in the sample's order (the driver's task): the sample as it is.
        self._pick_all = self._pick.tolist() == list(range(ch.SAMPLE_SIZE))
        self.overflow_mode = BufferOverflowMode.ERROR_ON_OVERFLOW
        self.deleted = False
        self.running = False
        self.overflows = 0
        self._buffer: deque = deque()
        self._overflowed = False

    # -- lifecycle (called by HIL after its checks) -------------------------------------------------

    def start(self, frequency: float, num_samples: int, realtime: bool) -> None:
        self.frequency = float(frequency)
        self.period_ns = 1e9 / self.frequency  # float: t_k = t_0 + round(k · period_ns)
        self.total = int(num_samples)
        self.realtime = realtime
        self.next_index = 0
        self.shift_ns = 0
        self.extra_periods = 0
        self._armed = -1
        self._buffer.clear()
        self._overflowed = False
        self.overflows = 0
        self._schedule = {}
        for fault in self.board.settings.faults:
            self._schedule.setdefault(fault.sample_index(self.frequency), []).append(fault)
        self.start_ns = time.monotonic_ns() if realtime else 0
        self.running = True

    def stop(self) -> None:
        self.running = False

    # -- sampling ---------------------------------------------------------------------------------

    def _due_ns(self, k: int) -> int:
        """When sample k is taken [ns], after the faults due at k (and any stall asked for since)."""
        board = self.board
        if self._armed < k:
            self._armed = k
            for fault in self._schedule.pop(k, ()):
                board.apply_fault(fault)
        if board.pending_stall_s:
            self.shift_ns += round(board.pending_stall_s * 1e9)
            self.extra_periods += round(board.pending_stall_s * self.frequency)
            board.pending_stall_s = 0.0
        return self.start_ns + round(k * self.period_ns) + self.shift_ns

    def _finished(self) -> bool:
        return self.next_index >= self.total

    def _acquire(self, k: int, due_ns: int) -> None:
        """Take sample k: advance the plant (k ≥ 1), read it, deliver it to the buffer."""
        board = self.board
        if k > 0:
            board.advance(1 + self.extra_periods, 1.0 / self.frequency)
        self.extra_periods = 0
        sample = board.sample(consume=True)
        self.next_index = k + 1
        board.stats["samples_acquired"] += 1
        if board.pending_drops:
            board.pending_drops -= 1
            board.stats["samples_dropped"] += 1
            return
        if len(self._buffer) >= self.samples_in_buffer:
            self.overflows += 1
            board.stats["overflows"] += 1
            if self.overflow_mode == BufferOverflowMode.OVERWRITE_ON_OVERFLOW:
                self._buffer.popleft()
            elif self.overflow_mode == BufferOverflowMode.DISCARD_ON_OVERFLOW:
                return
            else:
                self._overflowed = True
                return
        self._buffer.append((k, due_ns, sample if self._pick_all else sample[self._pick]))

    def catch_up(self) -> None:
        """Realtime: acquire every sample whose time has come (commands written so far apply)."""
        if not (self.running and self.realtime):
            return
        now = time.monotonic_ns()
        while not self._finished():
            due = self._due_ns(self.next_index)
            self.board.check_plugged()
            if due > now:
                return
            self._acquire(self.next_index, due)

    def read(self, num_samples: int) -> list:
        """Up to `num_samples` samples, oldest first: (index, time [ns], values of the task's
        channels); blocks (realtime) until they have come; fewer (even none) once the task is
        stopped or has taken all its samples."""
        board = self.board
        while len(self._buffer) < num_samples and self.running and not self._finished():
            due = self._due_ns(self.next_index)
            board.check_plugged()
            if self.realtime:
                self.catch_up()
                if len(self._buffer) >= num_samples or self._overflowed:
                    break
                wait_ns = self._due_ns(self.next_index) - time.monotonic_ns()
                if wait_ns > 0:
                    time.sleep(wait_ns / 1e9)
            else:
                self._acquire(self.next_index, due)
        board.check_plugged()
        if self._overflowed:
            self._overflowed = False
            raise HILError(QERR_BUFFER_OVERFLOW, f"task_read: more than samples_in_buffer = {self.samples_in_buffer} "
                                                 "samples came since the last read (ERROR_ON_OVERFLOW)")
        taken = [self._buffer.popleft() for _ in range(min(num_samples, len(self._buffer)))]
        if taken:
            board.last_sample_index, board.last_sample_time_ns = taken[-1][0], taken[-1][1]
            board.stats["samples_read"] += len(taken)
        return taken


class EmulatedBoard:
    """The board and the arm behind it. Besides what HIL uses, its public parts are for tests
    and for the driver's own checks: the fault calls (`unplug`, `replug`, `stall_clock`,
    `drop_samples`, `corrupt`, `heat`), `modes`, `led`, `profile_options`, `double_properties`,
    `last_sample_index` / `last_sample_time_ns` (of the last sample task_read returned) and
    `stats` (samples acquired, read, dropped, overflows; physics periods and the wall time spent
    in them, physics_ns)."""

    def __init__(self, settings: BoardSettings) -> None:
        self.settings = settings
        self.backing = build_backing(settings)
        position, _, _, _ = self.backing.state()
        self.modes = [POSITION_MODE] * 4
        self.profile = Profile(position)
        self.profile_options = {j: {"config": 0, "velocity": 0.0, "acceleration": 0.0} for j in range(4)}
        self.position_command = np.array(position, dtype=float)
        self.pwm_command = np.zeros(4)
        self.gripper_command = settings.initial_gripper
        self.gripper = settings.initial_gripper
        self.led = np.zeros(3)
        self.temperature = np.full(5, settings.ambient_temperature)
        stall = np.array(settings.stall_current + (0.0,))
        per_pwm = np.append(self.backing.torque_per_pwm, 0.0)
        # current [A] = torque [N·m] · amperes_per_newton_metre (0 on joints without physics)
        self._amperes_per_nm = np.divide(stall, per_pwm, out=np.zeros(5), where=per_pwm > 0)
        self._amperes_per_nm_list = self._amperes_per_nm[:4].tolist()
        self.double_properties = {}
        self.unplugged = False
        self.generation = 0  # counts replugs: a card opened before one is dead
        self.pending_stall_s = 0.0
        self.pending_drops = 0
        self._corruptions = []  # [sample index, value, samples left]
        self.task = None  # the task using the hardware clock
        self.last_sample_index, self.last_sample_time_ns = None, None
        self.stats = dict(samples_acquired=0, samples_read=0, samples_dropped=0, overflows=0,
                          physics_periods=0, physics_ns=0)

    # -- faults, in process -----------------------------------------------------------------------

    def unplug(self) -> None:
        """The USB cable is pulled: every later HIL call but close() and is_valid() raises."""
        self.unplugged = True

    def replug(self) -> None:
        """The cable is back: the card can be opened again (handles opened before stay dead)."""
        self.unplugged = False
        self.generation += 1

    def stall_clock(self, delay: float) -> None:
        """The next sample not yet taken comes `delay` [s] late (and the schedule with it)."""
        if not (isinstance(delay, (int, float)) and math.isfinite(delay) and delay > 0):
            raise ValueError(f"delay = {delay!r}; allowed: > 0 s")
        self.pending_stall_s += float(delay)

    def drop_samples(self, count: int = 1) -> None:
        """The next `count` samples are never delivered."""
        self.pending_drops += int(count)

    def corrupt(self, channel: int, value: float = math.nan, count: int = 1) -> None:
        """Read channel `channel` reads `value` in the next `count` samples (and immediate reads meanwhile)."""
        if channel not in ch.SAMPLE_INDEX:
            raise ValueError(f"channel {channel} is not a read channel of qarm_usb")
        self._corruptions.append([ch.SAMPLE_INDEX[channel], float(value), int(count)])

    def heat(self, joint: int, temperature: float) -> None:
        """Joint `joint`'s (0-4) motor is at `temperature` [°C] now; it cools by the thermal model."""
        self.temperature[int(joint)] = float(temperature)

    def apply_fault(self, fault) -> None:
        """A scheduled `Fault`, at its sample."""
        if fault.kind == "unplug":
            self.unplug()
        elif fault.kind == "stall":
            self.stall_clock(fault.delay)
        elif fault.kind == "drop":
            self.drop_samples(fault.count)
        elif fault.kind == "corrupt":
            self.corrupt(fault.channel, fault.value, fault.count)
        elif fault.kind == "hot":
            self.heat(fault.joint, fault.temperature)

    def check_plugged(self) -> None:
        if self.unplugged:
            raise HILError(QERR_BOARD_NOT_FOUND, "the qarm_usb board is unplugged")

    # -- options and commands ---------------------------------------------------------------------

    def set_options(self, text: str) -> None:
        """Quanser's QArm options: jN_mode (0 position, 1 PWM), gripper_mode, jN_profile_config,
        jN_profile_velocity [rad/s], jN_profile_acceleration [rad/s²], N = 0..3; name=value pairs
        separated by ';' (Quanser's QArm code) or ',' (the HIL documentation's form). Unknown names
        and bad values are refused (QERR_INVALID_ARGUMENT) rather than ignored: a typo would
        otherwise leave a joint in a mode the caller did not ask for."""
        modes = list(self.modes)
        profile = {j: dict(v) for j, v in self.profile_options.items()}
        for pair in text.replace(",", ";").split(";"):
            pair = pair.strip().rstrip("\0")
            if not pair:
                continue
            name, sep, value = pair.partition("=")
            name = name.strip()
            try:
                number = float(value)
            except ValueError:
                number = math.nan
            if not sep or not math.isfinite(number):
                raise HILError(QERR_INVALID_ARGUMENT, f"card option {pair!r} is not name=number")
            if name == "gripper_mode":
                if number not in (0, 1):
                    raise HILError(QERR_INVALID_ARGUMENT, f"gripper_mode = {value}; allowed: 0, 1")
                continue
            if len(name) > 3 and name[0] == "j" and name[1] in "0123" and name[2] == "_":
                joint, option = int(name[1]), name[3:]
                if option == "mode":
                    if number not in (POSITION_MODE, PWM_MODE):
                        raise HILError(QERR_INVALID_ARGUMENT, f"{name} = {value}; allowed: 0 (position), 1 (PWM)")
                    modes[joint] = int(number)
                    continue
                if option in ("profile_config", "profile_velocity", "profile_acceleration") and number >= 0:
                    profile[joint][option[len("profile_"):]] = number
                    continue
            raise HILError(QERR_INVALID_ARGUMENT, f"card option {pair!r} is not a qarm_usb option (jN_mode, "
                                                  "gripper_mode, jN_profile_config/velocity/acceleration >= 0)")
        why = self.backing.check_modes(modes)
        if why:
            raise HILError(QERR_NOT_SUPPORTED, why)
        self.catch_up()
        for j in range(4):
            if modes[j] != self.modes[j]:
                self.backing.servo.reset(j)
                if modes[j] == POSITION_MODE:  # the servo takes over where the joint is
                    position, _, _, _ = self.backing.state()
                    self.profile.position[j], self.profile.velocity[j] = position[j], 0.0
                    self.position_command[j] = position[j]
        self.modes = modes
        self.profile_options = profile
        self.profile.velocity_limit[:] = [profile[j]["velocity"] for j in range(4)]
        self.profile.acceleration_limit[:] = [profile[j]["acceleration"] for j in range(4)]

    def write_other(self, channels, values) -> None:
        """Other write channels (already checked against the map). A non-finite position or
        gripper command is ignored (the last one is held); PWM is applied as the amplifier does
        (clip to [-1, 1], NaN as 0; `sample` reports the applied value)."""
        self.catch_up()
        for channel, value in zip(channels, values):
            value = float(value)
            if channel <= 1003:
                if math.isfinite(value):
                    self.position_command[channel - 1000] = value
            elif channel == ch.GRIPPER_COMMAND:
                if math.isfinite(value):
                    self.gripper_command = value
            elif channel <= 11003:
                self.pwm_command[channel - 11000] = value
            else:
                self.led[channel - 11005] = value

    # -- plant ------------------------------------------------------------------------------------

    def catch_up(self) -> None:
        if self.task is not None:
            self.task.catch_up()

    def advance(self, periods: int, period: float) -> None:
        """`periods` periods of `period` [s] under the held commands."""
        started = time.perf_counter_ns()
        decay = 1.0 - math.exp(-period / self.settings.thermal_time_constant)
        ambient, rise = self.settings.ambient_temperature, self.settings.temperature_rise
        # Python floats, motor by motor (the same operations, in the same order, as on arrays of 4)
        amperes_per_nm = self._amperes_per_nm_list
        motors = self.temperature[:4].tolist()  # the gripper's motor is not simulated (no current)
        for _ in range(periods):
            self.profile.advance(self.position_command, period)
            self.backing.step(self.modes, self.pwm_command, self.profile)
            for j, torque in enumerate(self.backing.torque_list()):
                current = torque * amperes_per_nm[j]
                motors[j] = motors[j] + (ambient + rise * current * current - motors[j]) * decay
        self.temperature[:4] = motors
        self.gripper = min(max(self.gripper_command, 0.0), 1.0)
        self.stats["physics_periods"] += periods
        self.stats["physics_ns"] += time.perf_counter_ns() - started

    def sample(self, consume: bool = False) -> np.ndarray:
        """The 25 read channels now (channels.SAMPLE_INDEX order); `consume`: this is a task's
        sample, which uses up one sample of each corruption."""
        # Built as a list of Python floats, one array at the end (cheaper than seven slice writes).
        position, velocity, torque, duty = self.backing.measured_lists()
        amperes_per_nm = self._amperes_per_nm_list
        values = [torque[0] * amperes_per_nm[0], torque[1] * amperes_per_nm[1], torque[2] * amperes_per_nm[2],
                  torque[3] * amperes_per_nm[3], 0.0]
        values += position
        values.append(float(self.gripper))
        values += velocity
        values.append(0.0)
        values += self.temperature.tolist()
        values += duty
        values.append(0.0)
        if self._corruptions:
            for corruption in self._corruptions:
                values[corruption[0]] = corruption[1]
                if consume:
                    corruption[2] -= 1
            if consume:
                self._corruptions = [c for c in self._corruptions if c[2] > 0]
        return np.array(values)


__all__ = ["EmulatedBoard", "Task", "INFINITE_SAMPLES"]
