"""`HIL`: Quanser's `quanser.hardware.HIL` call shapes for the emulated board type "qarm_usb".

Call shapes, argument order and return values follow Quanser's Python wrapper
(quanser/hardware/hil.py of the Quanser SDK, read in a public copy) and pal.products.qarm.QArm:

    HIL(card_type=None, card_identifier=None)    opens at once when given
    open(card_type, card_identifier); close(); is_valid() -> bool
    set_card_specific_options(options, size)
    set_double_property(properties, num_properties, buffer)
    read(analog_channels, num_analog_channels, encoder_channels, num_encoder_channels,
         digital_channels, num_digital_channels, other_channels, num_other_channels,
         analog_buffer, encoder_buffer, digital_buffer, other_buffer)
    write(analog_channels, num_analog_channels, pwm_channels, num_pwm_channels,
          digital_channels, num_digital_channels, other_channels, num_other_channels,
          analog_buffer, pwm_buffer, digital_buffer, other_buffer)
    read_analog(channels, num_channels, buffer), read_other(...), write_other(...)
    task_create_reader(samples_in_buffer, analog_channels, num_analog_channels, encoder_channels,
                       num_encoder_channels, digital_channels, num_digital_channels,
                       other_channels, num_other_channels) -> task
    task_set_buffer_overflow_mode(task, mode); task_get_buffer_overflows(task) -> int
    task_start(task, clock, frequency, num_samples)
    task_read(task, num_samples, analog_buffer, encoder_buffer, digital_buffer, other_buffer) -> int
    task_stop(task); task_delete(task); task_stop_all(); task_delete_all()

Types: channel arrays are read as uint32 (numpy int32 or uint32, or array.array 'i'/'I');
analog and other buffers float64, encoder buffers int32, digital buffers int8 (t_boolean),
numpy arrays or array.array, contiguous; a task buffer holds num_channels · num_samples values,
sample after sample. `task_read` returns the number of samples read: num_samples, or fewer (0
included) once the task is stopped or has taken its num_samples. Every failure is a HILError.

Where the emulator is stricter than the card (the wrapper hands raw memory to C, which cannot
see a Python buffer's length or type): a buffer of the wrong length or element type, or a channel
array that is not 4-byte integers, is refused with a HILError (the card would read or write past
the buffer, or misread its bytes). An object without the buffer protocol (a list) raises
TypeError, as cffi's from_buffer does in Quanser's wrapper.

Choices where Quanser's documentation is silent (each a HILError code of quanser_errors.h):
- task_read on a task never started: QERR_INVALID_OPERATION_HANDLE (the board-level operation
  of a task exists once it is started). On a stopped task: returns what is left, then 0, as
  documented.
- an unplugged board: QERR_BOARD_NOT_FOUND on every call but close() (which frees the handle
  and succeeds) and is_valid() (True until close: the handle is still open); open() of an
  unplugged board too.
- any call on a closed card: QERR_INVALID_CARD_HANDLE (the wrapper passes NULL for a closed
  card); on a deleted task, QERR_INVALID_TASK_HANDLE.
- clocks: HARDWARE_CLOCK_0 and the system clocks; one task at a time on the board
  (QERR_HARDWARE_CLOCK_IN_USE); frequency above 100 kHz QERR_CLOCK_FREQUENCY_TOO_HIGH, below
  the plant's slowest period (1 Hz) QERR_CLOCK_FREQUENCY_TOO_LOW.
- buffer overflow modes WAIT_ON_OVERFLOW and SYNCHRONIZED: QERR_NOT_SUPPORTED (Quanser: for
  simulated cards only; this emulates the hardware card).
- a task over digital or encoder channels: refused, the QArm has none in its map.
"""

from __future__ import annotations

import numpy as np

from sim_plant.hil_emulator import channels as ch
from sim_plant.hil_emulator.board import Task
from sim_plant.hil_emulator.enumerations import BufferOverflowMode, Clock
from sim_plant.hil_emulator import errors as e
from sim_plant.hil_emulator.errors import HILError
from sim_plant.hil_emulator.settings import get_board
from rbf_controller.core.validation import ConfigError

BOARD_TYPE = "qarm_usb"
SUPPORTED_CLOCKS = (Clock.HARDWARE_CLOCK_0, Clock.SYSTEM_CLOCK_1, Clock.SYSTEM_CLOCK_2, Clock.SYSTEM_CLOCK_3,
                    Clock.SYSTEM_CLOCK_4)
MAX_FREQUENCY_HZ = 1e5  # the plants' shortest sample period, 10 µs
FLOAT64, INT32, INT8 = ("d",), ("i", "l"), ("b", "B", "?", "c")
_GROUPS = {  # group: (channels allowed, missing-channels code, invalid-channel code, missing-buffer code, formats)
    "analog input": (ch.ANALOG_READ, e.QERR_MISSING_ANALOG_INPUTS, e.QERR_INVALID_ANALOG_INPUT_CHANNEL,
                     e.QERR_MISSING_ANALOG_INPUT_BUFFER, FLOAT64),
    "encoder input": ((), e.QERR_MISSING_ENCODER_INPUTS, e.QERR_INVALID_ENCODER_INPUT_CHANNEL,
                      e.QERR_MISSING_ENCODER_INPUT_BUFFER, INT32),
    "digital input": ((), e.QERR_MISSING_DIGITAL_INPUTS, e.QERR_INVALID_DIGITAL_INPUT_CHANNEL,
                      e.QERR_MISSING_DIGITAL_INPUT_BUFFER, INT8),
    "other input": (ch.OTHER_READ, e.QERR_MISSING_OTHER_INPUTS, e.QERR_INVALID_OTHER_INPUT_CHANNEL,
                    e.QERR_MISSING_OTHER_INPUT_BUFFER, FLOAT64),
    "analog output": ((), e.QERR_MISSING_ANALOG_OUTPUTS, e.QERR_INVALID_ANALOG_OUTPUT_CHANNEL,
                      e.QERR_MISSING_ANALOG_OUTPUT_BUFFER, FLOAT64),
    "PWM output": ((), e.QERR_MISSING_PWM_OUTPUTS, e.QERR_INVALID_PWM_OUTPUT_CHANNEL,
                   e.QERR_MISSING_PWM_OUTPUT_BUFFER, FLOAT64),
    "digital output": ((), e.QERR_MISSING_DIGITAL_OUTPUTS, e.QERR_INVALID_DIGITAL_OUTPUT_CHANNEL,
                       e.QERR_MISSING_DIGITAL_OUTPUT_BUFFER, INT8),
    "other output": (ch.OTHER_WRITE, e.QERR_MISSING_OTHER_OUTPUTS, e.QERR_INVALID_OTHER_OUTPUT_CHANNEL,
                     e.QERR_MISSING_OTHER_OUTPUT_BUFFER, FLOAT64),
}
_ALLOWED = {group: frozenset(spec[0]) for group, spec in _GROUPS.items()}


def _count(value, what: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < 0:
        raise HILError(e.QERR_INVALID_ARGUMENT, f"{what} = {value!r}; allowed: an integer >= 0")
    return int(value)


def _view(buffer, formats, what: str, writable: bool) -> np.ndarray:
    """`buffer` as a flat numpy view of its memory; refuses another element type."""
    view = memoryview(buffer)  # TypeError without the buffer protocol, as cffi's from_buffer
    fmt = view.format.lstrip("@=")
    if fmt not in formats or view.itemsize != {"d": 8, "i": 4, "l": 4}.get(fmt, 1) or view.ndim != 1:
        raise HILError(e.QERR_INVALID_ARGUMENT, f"{what}: element type {view.format!r} ({view.itemsize} bytes, "
                                                f"{view.ndim}-D); allowed: a 1-D {_TYPE_NAMES[formats]} array")
    if not view.contiguous:
        raise HILError(e.QERR_INVALID_ARGUMENT, f"{what}: not contiguous in memory")
    if writable and view.readonly:
        raise HILError(e.QERR_INVALID_ARGUMENT, f"{what}: read-only, cannot receive the values")
    dtype = {"d": np.float64, "i": np.int32, "l": np.int32}.get(fmt, np.int8)
    return np.frombuffer(view, dtype=dtype)


_TYPE_NAMES = {FLOAT64: "float64", INT32: "int32", INT8: "int8"}


def _channels(channels, num, group: str, call: str) -> tuple:
    """The channel numbers of `group` asked for, checked against the qarm_usb map."""
    allowed, missing, invalid, _, _ = _GROUPS[group]
    num = _count(num, f"{call}: num {group} channels")
    if num == 0:
        return ()
    if channels is None:
        raise HILError(missing, f"{call}: {num} {group} channels but channels None")
    view = memoryview(channels)
    key = (group, num, view.format, view.itemsize, view.tobytes())
    picked = _CHECKED.get(key)
    if picked is not None:
        return picked
    fmt = view.format.lstrip("@=")
    if fmt not in ("i", "I", "l", "L") or view.itemsize != 4 or view.ndim != 1:
        raise HILError(e.QERR_INVALID_ARGUMENT, f"{call}: {group} channels of element type {view.format!r} "
                                                f"({view.itemsize} bytes); allowed: int32 or uint32")
    values = np.frombuffer(view, dtype=np.uint32 if fmt in ("I", "L") else np.int32)
    if len(values) < num:
        raise HILError(e.QERR_INVALID_ARGUMENT, f"{call}: {num} {group} channels but the array holds {len(values)}")
    picked = tuple(int(c) for c in values[:num])
    for c in picked:
        if c not in _ALLOWED[group]:
            raise HILError(invalid, f"{call}: {group} channel {c} is not in the qarm_usb map")
    if len(_CHECKED) < 256:  # the few channel lists a driver uses, checked once each
        _CHECKED[key] = picked
    return picked


_CHECKED: dict = {}
_FLOAT64_GROUPS = frozenset(group for group, spec in _GROUPS.items() if spec[4] is FLOAT64)


def _buffer(buffer, size: int, group: str, call: str, writable: bool):
    """A buffer of exactly `size` values of `group`'s type (None when size is 0 and none is given)."""
    # The driver's case, each sample: a 1-D contiguous native float64 numpy array of the right
    # length is its own view (what `_view` would build); anything else goes through every check.
    if (type(buffer) is np.ndarray and buffer.ndim == 1 and len(buffer) == size and buffer.dtype.char == "d"
            and group in _FLOAT64_GROUPS and buffer.dtype.isnative and buffer.flags.c_contiguous
            and (not writable or buffer.flags.writeable)):
        return buffer
    _, _, _, missing, formats = _GROUPS[group]
    if size == 0 and buffer is None:
        return None
    if buffer is None:
        raise HILError(missing, f"{call}: {size} {group} values wanted but the buffer is None")
    view = _view(buffer, formats, f"{call}: {group} buffer", writable)
    if len(view) != size:
        code = missing if len(view) < size else e.QERR_INVALID_ARGUMENT
        raise HILError(code, f"{call}: {group} buffer of {len(view)} values; needed: {size}")
    return view


class HIL:
    """Quanser's HIL class for the emulated "qarm_usb" (see the module docstring). `board` (not
    in Quanser's API) is the `EmulatedBoard` behind an open card, for faults and inspection."""

    def __init__(self, card_type=None, card_identifier=None) -> None:
        self._board = None
        self._tasks = []
        if card_type is not None or card_identifier is not None:
            self.open(card_type, card_identifier)

    # -- life cycle -------------------------------------------------------------------------------

    def open(self, card_type, card_identifier) -> None:
        self.close()
        if card_type != BOARD_TYPE:
            raise HILError(e.QERR_UNRECOGNIZED_BOARD_TYPE, f"board type {card_type!r}; the emulator has {BOARD_TYPE!r}")
        board = get_board(card_identifier) if isinstance(card_identifier, str) else None
        if board is None:
            raise HILError(e.QERR_BOARD_NOT_FOUND, f"no emulated qarm_usb {card_identifier!r} (register_board it)")
        board.check_plugged()
        self._board, self._generation = board, board.generation

    def close(self) -> None:
        if self._board is None:
            return
        for task in list(self._tasks):
            self._drop_task(task)
        self._board = None

    def is_valid(self) -> bool:
        return self._board is not None

    @property
    def board(self):
        return self._board

    def _card(self):
        board = self._board
        if board is None:
            raise HILError(e.QERR_INVALID_CARD_HANDLE, "the card is not open (closed or never opened)")
        board.check_plugged()
        if board.generation != self._generation:
            raise HILError(e.QERR_BOARD_NOT_FOUND, "the board was unplugged since this card was opened")
        return board

    # -- configuration ----------------------------------------------------------------------------

    def set_card_specific_options(self, options, size) -> None:
        board = self._card()
        if not isinstance(options, str):
            raise HILError(e.QERR_INVALID_ARGUMENT, f"options = {options!r}; allowed: a string")
        size = _count(size, "set_card_specific_options: size")
        board.set_options(options[:size])

    def set_double_property(self, properties, num_properties, buffer) -> None:
        """Accepted and kept in board.double_properties (Quanser's QArm sets the servos' PID gains
        this way, properties 128-141); the emulator's servo does not use them."""
        board = self._card()
        num = _count(num_properties, "set_double_property: num_properties")
        codes, values = np.asarray(properties).ravel()[:num], np.asarray(buffer, dtype=float).ravel()
        if len(codes) != num or len(values) < num:
            raise HILError(e.QERR_INVALID_ARGUMENT, f"set_double_property: {num} properties, {len(codes)} codes, "
                                                    f"{len(values)} values")
        board.double_properties.update({int(c): float(v) for c, v in zip(codes, values[:num])})

    # -- immediate I/O ----------------------------------------------------------------------------

    def read(self, analog_channels, num_analog_channels, encoder_channels, num_encoder_channels,
             digital_channels, num_digital_channels, other_channels, num_other_channels,
             analog_buffer, encoder_buffer, digital_buffer, other_buffer) -> None:
        board = self._card()
        analog = _channels(analog_channels, num_analog_channels, "analog input", "read")
        _channels(encoder_channels, num_encoder_channels, "encoder input", "read")
        _channels(digital_channels, num_digital_channels, "digital input", "read")
        other = _channels(other_channels, num_other_channels, "other input", "read")
        analog_out = _buffer(analog_buffer, len(analog), "analog input", "read", writable=True)
        other_out = _buffer(other_buffer, len(other), "other input", "read", writable=True)
        board.catch_up()
        board.check_plugged()
        sample = board.sample()
        if analog:
            analog_out[:] = sample[[ch.SAMPLE_INDEX[c] for c in analog]]
        if other:
            other_out[:] = sample[[ch.SAMPLE_INDEX[c] for c in other]]

    def write(self, analog_channels, num_analog_channels, pwm_channels, num_pwm_channels,
              digital_channels, num_digital_channels, other_channels, num_other_channels,
              analog_buffer, pwm_buffer, digital_buffer, other_buffer) -> None:
        board = self._card()
        _channels(analog_channels, num_analog_channels, "analog output", "write")
        _channels(pwm_channels, num_pwm_channels, "PWM output", "write")
        _channels(digital_channels, num_digital_channels, "digital output", "write")
        other = _channels(other_channels, num_other_channels, "other output", "write")
        values = _buffer(other_buffer, len(other), "other output", "write", writable=False)
        if other:
            board.write_other(other, values.tolist())  # a copy, as Python floats
            board.check_plugged()

    def read_analog(self, channels, num_channels, buffer) -> None:
        self.read(channels, num_channels, None, 0, None, 0, None, 0, buffer, None, None, None)

    def read_other(self, channels, num_channels, buffer) -> None:
        self.read(None, 0, None, 0, None, 0, channels, num_channels, None, None, None, buffer)

    def write_other(self, channels, num_channels, buffer) -> None:
        self.write(None, 0, None, 0, None, 0, channels, num_channels, None, None, None, buffer)

    # -- tasks ------------------------------------------------------------------------------------

    def task_create_reader(self, samples_in_buffer, analog_channels, num_analog_channels,
                           encoder_channels, num_encoder_channels, digital_channels, num_digital_channels,
                           other_channels, num_other_channels) -> Task:
        board = self._card()
        samples = _count(samples_in_buffer, "task_create_reader: samples_in_buffer")
        if samples < 1:
            raise HILError(e.QERR_INVALID_ARGUMENT, "task_create_reader: samples_in_buffer = 0; allowed: >= 1")
        analog = _channels(analog_channels, num_analog_channels, "analog input", "task_create_reader")
        _channels(encoder_channels, num_encoder_channels, "encoder input", "task_create_reader")
        _channels(digital_channels, num_digital_channels, "digital input", "task_create_reader")
        other = _channels(other_channels, num_other_channels, "other input", "task_create_reader")
        task = Task(board, samples, analog, other)
        self._tasks.append(task)
        return task

    def _task(self, task) -> Task:
        self._card()
        if not isinstance(task, Task) or task.deleted or task not in self._tasks:
            raise HILError(e.QERR_INVALID_TASK_HANDLE, "not a live task of this card (deleted, or another card's)")
        return task

    def task_set_buffer_overflow_mode(self, task, mode) -> None:
        task = self._task(task)
        if mode in (BufferOverflowMode.WAIT_ON_OVERFLOW, BufferOverflowMode.SYNCHRONIZED):
            raise HILError(e.QERR_NOT_SUPPORTED, f"buffer overflow mode {mode}: for simulated cards only")
        if mode not in (BufferOverflowMode.ERROR_ON_OVERFLOW, BufferOverflowMode.OVERWRITE_ON_OVERFLOW,
                        BufferOverflowMode.DISCARD_ON_OVERFLOW):
            raise HILError(e.QERR_INVALID_ARGUMENT, f"buffer overflow mode {mode!r}; allowed: BufferOverflowMode")
        task.overflow_mode = mode

    def task_get_buffer_overflows(self, task) -> int:
        return self._task(task).overflows

    def task_start(self, task, clock, frequency, num_samples) -> None:
        task = self._task(task)
        board = task.board
        if clock not in SUPPORTED_CLOCKS:
            raise HILError(e.QERR_CLOCK_NOT_SUPPORTED, f"clock {clock!r}; allowed: HARDWARE_CLOCK_0, SYSTEM_CLOCK_1..4")
        if not isinstance(frequency, (int, float, np.integer, np.floating)) or not frequency > 0:
            raise HILError(e.QERR_CLOCK_FREQUENCY_NOT_POSITIVE, f"frequency = {frequency!r} Hz")
        if frequency > MAX_FREQUENCY_HZ:
            raise HILError(e.QERR_CLOCK_FREQUENCY_TOO_HIGH, f"frequency = {frequency:g} Hz; allowed: <= 1e5")
        num = _count(num_samples, "task_start: num_samples")
        if num < 1:
            raise HILError(e.QERR_INVALID_ARGUMENT, "task_start: num_samples = 0; allowed: >= 1")
        if board.task is not None and board.task is not task and board.task.running:
            raise HILError(e.QERR_HARDWARE_CLOCK_IN_USE, "another task of this board is running")
        try:
            board.backing.set_period(1.0 / float(frequency))
        except ConfigError as error:
            raise HILError(e.QERR_CLOCK_FREQUENCY_TOO_LOW, str(error)) from None
        board.task = task
        task.start(frequency, num, realtime=board.settings.clock == "realtime")

    def task_read(self, task, num_samples, analog_buffer, encoder_buffer, digital_buffer, other_buffer) -> int:
        task = self._task(task)
        num = _count(num_samples, "task_read: num_samples")
        if num > task.samples_in_buffer:
            raise HILError(e.QERR_TOO_MANY_SAMPLES_FOR_BUFFER, f"task_read: {num} samples, the task buffers "
                                                               f"{task.samples_in_buffer}")
        na, no = len(task.analog_channels), len(task.other_channels)
        analog_out = _buffer(analog_buffer, na * num, "analog input", "task_read", writable=True)
        other_out = _buffer(other_buffer, no * num, "other input", "task_read", writable=True)
        if encoder_buffer is not None:
            _view(encoder_buffer, INT32, "task_read: encoder buffer", writable=True)
        if digital_buffer is not None:
            _view(digital_buffer, INT8, "task_read: digital buffer", writable=True)
        if not hasattr(task, "total"):
            raise HILError(e.QERR_INVALID_OPERATION_HANDLE, "task_read before task_start")
        taken = task.read(num)
        for i, (_, _, values) in enumerate(taken):
            if na:
                analog_out[i * na:(i + 1) * na] = values[:na]
            if no:
                other_out[i * no:(i + 1) * no] = values[na:]
        return len(taken)

    def task_stop(self, task) -> None:
        self._task(task).stop()

    def task_delete(self, task) -> None:
        self._drop_task(self._task(task))

    def task_stop_all(self) -> None:
        self._card()
        for task in self._tasks:
            task.stop()

    def task_delete_all(self) -> None:
        self._card()
        for task in list(self._tasks):
            self._drop_task(task)

    def _drop_task(self, task: Task) -> None:
        task.stop()
        task.deleted = True
        if task.board.task is task:
            task.board.task = None
        self._tasks.remove(task)
