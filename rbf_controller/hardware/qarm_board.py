"""One session with a QArm's HIL card (board type "qarm_usb"), in PWM mode on chosen joints: the
channel map, the card's options, the hardware-clocked reader task, one write per sample and the
close sequence. No ROS; the HIL module is Quanser's `quanser.hardware` or the emulator
(`sim_plant.hil_api.load_hil`), the same code for both.

    hil = load_hil("emulator")                       # or "quanser"
    board = QArmBoard(hil, "0", pwm_joints=("shoulder_joint",), rate_hz=500.0)
    board.start()                                    # open, modes, start position, task running
    while ...:
        sample = board.read_sample()                 # blocks until the next hardware-clock sample
        board.write(pwm, LED_RUNNING)                # one value per pwm_joints entry, in that order
    board.close()                                    # PWM 0, task stop, task delete, card close

Channels (Quanser's pal.products.qarm.QArm; indices 0-4 of each group: base, shoulder, elbow
(`arm_joint`), wrist, gripper):
    read  analog 5-9 currents [A]; other 1000-1004 positions [rad] (gripper 0.1 open ... 0.9
          closed), 3000-3004 speeds [rad/s], 10000-10004 temperatures [°C], 11000-11004 measured PWM
    write other 1000-1003 position commands [rad] (position-mode joints), 1004 gripper,
          11000-11003 PWM duty cycle [-1, 1] (PWM-mode joints), 11005-11007 base LED RGB [0, 1]

Each sample is read into one preallocated array of 25 values (`Sample.values`: currents,
positions, speeds, temperatures, measured PWM, 5 each; the analog and other buffers handed to
task_read are views of it), and each write sends one preallocated buffer: the position-mode
joints' hold positions (read once at start, immediate read), the gripper's start position, the
PWM of the PWM-mode joints and the LED. Nothing is allocated per sample.
"""

from __future__ import annotations

import numpy as np

from rbf_controller.core.validation import ConfigError, check_real

QARM_JOINTS = ("base_joint", "shoulder_joint", "arm_joint", "wrist_joint", "gripper_joint")
ARM_JOINTS = QARM_JOINTS[:4]  # the four joints with a mode (position or PWM)

CURRENT_CHANNELS = tuple(range(5, 10))          # analog
POSITION_CHANNELS = tuple(range(1000, 1005))    # other
SPEED_CHANNELS = tuple(range(3000, 3005))
TEMPERATURE_CHANNELS = tuple(range(10000, 10005))
MEASURED_PWM_CHANNELS = tuple(range(11000, 11005))
READ_OTHER_CHANNELS = POSITION_CHANNELS + SPEED_CHANNELS + TEMPERATURE_CHANNELS + MEASURED_PWM_CHANNELS

POSITION_COMMAND_CHANNELS = tuple(range(1000, 1004))
GRIPPER_COMMAND_CHANNEL = 1004
PWM_COMMAND_CHANNELS = tuple(range(11000, 11004))
LED_CHANNELS = tuple(range(11005, 11008))

POSITION_MODE, PWM_MODE = 0, 1
# Quanser's QArm library sets these motion-profile options for every joint (position mode).
PROFILE_OPTIONS = "jN_profile_config=0;jN_profile_velocity=1.5708;jN_profile_acceleration=1.0472;"

BOARD_TYPE = "qarm_usb"
TASK_BUFFER_SAMPLES = 1000  # samples the card buffers for a late reader (2 s at 500 Hz)
INFINITE_SAMPLES = 2**32 - 1  # task_start's num_samples: until task_stop (Quanser's examples)

# The sample vector's layout: Sample.values[CURRENT] etc., shape (5,) each.
CURRENT, POSITION, SPEED, TEMPERATURE, MEASURED_PWM = (slice(0, 5), slice(5, 10), slice(10, 15),
                                                       slice(15, 20), slice(20, 25))
SAMPLE_SIZE = 25


def check_pwm_joints(pwm_joints) -> tuple[str, ...]:
    """`pwm_joints` as a tuple of distinct names among ARM_JOINTS (at least one); ConfigError otherwise."""
    if isinstance(pwm_joints, str) or not all(isinstance(name, str) for name in pwm_joints):
        raise ConfigError(f"pwm_joints = {pwm_joints!r}; allowed: a list of joint names among {list(ARM_JOINTS)}")
    names = tuple(pwm_joints)
    if not names:
        raise ConfigError(f"pwm_joints = []: no joint in PWM mode; allowed: one or more of {list(ARM_JOINTS)}")
    for name in names:
        if name not in ARM_JOINTS:
            raise ConfigError(f"pwm_joints: {name!r} is not a QArm joint with a PWM mode; allowed: {list(ARM_JOINTS)}")
    if len(set(names)) != len(names):
        raise ConfigError(f"pwm_joints = {list(names)}: a joint is named twice")
    return names


def card_options(pwm_joints) -> str:
    """The card-specific options: jN_mode 1 (PWM) for `pwm_joints`, 0 (position) for the others,
    gripper_mode 0, and Quanser's profile options for every joint."""
    names = check_pwm_joints(pwm_joints)
    modes = "".join(f"j{j}_mode={PWM_MODE if joint in names else POSITION_MODE};"
                    for j, joint in enumerate(ARM_JOINTS))
    profiles = "".join(PROFILE_OPTIONS.replace("jN", f"j{j}") for j in range(len(ARM_JOINTS)))
    return modes + "gripper_mode=0;" + profiles


class Sample:
    """The latest sample, in one array `values` (shape (25,)) and named views of it, shape (5,)
    each, in QARM_JOINTS order: current [A], position [rad] (gripper: 0.1 open ... 0.9 closed),
    speed [rad/s], temperature [°C], measured_pwm [-1, 1]. Overwritten by every read_sample:
    copy what must outlive it."""

    __slots__ = ("values", "current", "position", "speed", "temperature", "measured_pwm")

    def __init__(self) -> None:
        self.values = np.zeros(SAMPLE_SIZE)
        self.current, self.position, self.speed = self.values[CURRENT], self.values[POSITION], self.values[SPEED]
        self.temperature, self.measured_pwm = self.values[TEMPERATURE], self.values[MEASURED_PWM]


class QArmBoard:
    """A session with the qarm_usb card `identifier` through the HIL module `hil`.

    pwm_joints: the joints in PWM mode, in the order of `write`'s pwm values; the others are in
    position mode, holding the position read at start. rate_hz: the hardware clock's rate [Hz].
    Every HIL failure is the module's `hil.HILError` (`error_text` gives its one-line text).
    """

    def __init__(self, hil, identifier: str = "0", pwm_joints=ARM_JOINTS, rate_hz: float = 500.0,
                 task_buffer_samples: int = TASK_BUFFER_SAMPLES) -> None:
        self.hil = hil
        self.identifier = str(identifier)
        self.pwm_joints = check_pwm_joints(pwm_joints)
        self.pwm_indices = tuple(ARM_JOINTS.index(name) for name in self.pwm_joints)
        self.position_indices = tuple(j for j in range(len(ARM_JOINTS)) if j not in self.pwm_indices)
        self.rate_hz = check_real("rate_hz", rate_hz, low=1.0, high=10_000.0)
        self.task_buffer_samples = int(task_buffer_samples)
        self.options = card_options(self.pwm_joints)
        self.card = None
        self.task = None
        self.started = False
        self.closed = False
        self.start_position = np.zeros(len(QARM_JOINTS))  # [rad] (gripper: its position), read at start

        self.sample = Sample()
        # The card's buffers are views of the one sample array (contiguous float64).
        self._analog_buffer = self.sample.values[CURRENT]
        self._other_buffer = self.sample.values[5:]
        self._analog_channels = np.array(CURRENT_CHANNELS, dtype=np.int32)
        self._other_channels = np.array(READ_OTHER_CHANNELS, dtype=np.int32)
        # One write: hold positions of the position-mode joints, gripper, PWM of the PWM joints, LED.
        write_channels = ([POSITION_COMMAND_CHANNELS[j] for j in self.position_indices] + [GRIPPER_COMMAND_CHANNEL]
                          + [PWM_COMMAND_CHANNELS[j] for j in self.pwm_indices] + list(LED_CHANNELS))
        self._write_channels = np.array(write_channels, dtype=np.int32)
        self._write_buffer = np.zeros(len(write_channels))
        n_hold = len(self.position_indices) + 1
        self._hold = self._write_buffer[:n_hold]
        self._pwm_out = self._write_buffer[n_hold:n_hold + len(self.pwm_indices)]
        self._led_out = self._write_buffer[n_hold + len(self.pwm_indices):]

    # -- start ------------------------------------------------------------------------------------

    def start(self) -> None:
        """Open the card, set the joints' modes, read the start position (immediate read), write
        PWM 0 with the hold positions, then create and start the hardware-clocked reader task."""
        hil = self.hil
        self.card = card = hil.HIL()
        card.open(BOARD_TYPE, self.identifier)
        card.set_card_specific_options(self.options, hil.MAX_STRING_LENGTH)
        card.read(self._analog_channels, len(self._analog_channels), None, 0, None, 0,
                  self._other_channels, len(self._other_channels), self._analog_buffer, None, None, self._other_buffer)
        self.start_position[:] = self.sample.position
        self._hold[:] = [self.start_position[j] for j in self.position_indices] + [self.start_position[4]]
        self._pwm_out[:] = 0.0
        self._write_now()
        self.task = card.task_create_reader(self.task_buffer_samples, self._analog_channels,
                                            len(self._analog_channels), None, 0, None, 0,
                                            self._other_channels, len(self._other_channels))
        card.task_set_buffer_overflow_mode(self.task, hil.enumerations.BufferOverflowMode.OVERWRITE_ON_OVERFLOW)
        card.task_start(self.task, hil.Clock.HARDWARE_CLOCK_0, self.rate_hz, INFINITE_SAMPLES)
        self.started = True

    # -- the loop ---------------------------------------------------------------------------------

    def read_sample(self) -> Sample | None:
        """Block until the task's next sample and return it (`sample`, overwritten in place);
        None when the task delivered none (stopped, or it took all its samples)."""
        read = self.card.task_read(self.task, 1, self._analog_buffer, None, None, self._other_buffer)
        return self.sample if read == 1 else None

    def write(self, pwm, led) -> None:
        """Write `pwm` (one duty cycle per pwm_joints entry, in that order), `led` (RGB in [0, 1])
        and the position-mode joints' hold positions, in one call."""
        self._pwm_out[:] = pwm
        self._led_out[:] = led
        self._write_now()

    def _write_now(self) -> None:
        self.card.write(None, 0, None, 0, None, 0, self._write_channels, len(self._write_channels),
                        None, None, None, self._write_buffer)

    def buffer_overflows(self) -> int:
        """Samples the card's task buffer lost (OVERWRITE_ON_OVERFLOW keeps the newest)."""
        return int(self.card.task_get_buffer_overflows(self.task))

    # -- the end ----------------------------------------------------------------------------------

    def close(self, led=(0.0, 0.0, 0.0)) -> list[str]:
        """End the session, each step guarded so that a dead card does not skip the next: PWM 0 to
        every PWM joint (with `led`) if the card still answers, task_stop, task_delete, card
        close. Returns the steps that failed, as one-line texts ([] when all went through). A
        second call does nothing."""
        if self.closed:
            return []
        self.closed = True
        failed = []
        card = self.card
        if card is None:
            return failed
        if card.is_valid():
            self._pwm_out[:] = 0.0
            self._led_out[:] = led
            self._guarded(failed, "PWM 0", self._write_now)
        if self.task is not None:
            self._guarded(failed, "task_stop", card.task_stop, self.task)
            self._guarded(failed, "task_delete", card.task_delete, self.task)
        self._guarded(failed, "close", card.close)
        return failed

    def _guarded(self, failed: list, step: str, call, *args) -> None:
        try:
            call(*args)
        except self.hil.HILError as error:
            failed.append(f"{step}: {error_text(error)}")

    @property
    def pwm_written(self) -> np.ndarray:
        """The PWM last written, one per pwm_joints entry (a view; read only)."""
        return self._pwm_out


def error_text(error) -> str:
    """A HILError as one line: its message (`get_error_message()`, Quanser's text) or str()."""
    try:
        text = error.get_error_message()
    except Exception:  # noqa: BLE001 - any HILError-like object still gets a line
        text = ""
    return " ".join(str(text or error).split())


__all__ = ["QArmBoard", "Sample", "card_options", "check_pwm_joints", "error_text", "QARM_JOINTS", "ARM_JOINTS",
           "CURRENT_CHANNELS", "POSITION_CHANNELS", "SPEED_CHANNELS", "TEMPERATURE_CHANNELS", "MEASURED_PWM_CHANNELS",
           "POSITION_COMMAND_CHANNELS", "GRIPPER_COMMAND_CHANNEL", "PWM_COMMAND_CHANNELS", "LED_CHANNELS",
           "PROFILE_OPTIONS"]
