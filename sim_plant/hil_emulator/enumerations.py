"""The enumerations of `quanser.hardware.enumerations` that a QArm driver uses, with Quanser's values.

Values as in Quanser's Python wrapper (quanser/hardware/enumerations.py of the Quanser SDK, read
in a public copy): Clock.SYSTEM_CLOCK_1..4 = -1..-4, HARDWARE_CLOCK_0..19 = 0..19;
BufferOverflowMode ERROR_ON_OVERFLOW 0, OVERWRITE_ON_OVERFLOW 1, DISCARD_ON_OVERFLOW 2,
WAIT_ON_OVERFLOW 3, SYNCHRONIZED 4. Like Quanser's, these are plain classes of int constants.
"""

from __future__ import annotations


class Clock:
    """The clocks that time a task (Quanser's `Clock`)."""

    __slots__ = ()

    SYSTEM_CLOCK_4 = -4
    SYSTEM_CLOCK_3 = -3
    SYSTEM_CLOCK_2 = -2
    SYSTEM_CLOCK_1 = -1


for _index in range(20):
    setattr(Clock, f"HARDWARE_CLOCK_{_index}", _index)
del _index


class BufferOverflowMode:
    """How a task handles a full task buffer (Quanser's `BufferOverflowMode`)."""

    __slots__ = ()

    ERROR_ON_OVERFLOW = 0      # the next task_read raises QERR_BUFFER_OVERFLOW (the card's default)
    OVERWRITE_ON_OVERFLOW = 1  # the oldest samples are dropped: task_read gets the newest ones
    DISCARD_ON_OVERFLOW = 2    # the new samples are dropped: task_read gets the oldest ones
    WAIT_ON_OVERFLOW = 3       # Quanser: simulated cards only (the emulator refuses it, as a hardware card)
    SYNCHRONIZED = 4           # Quanser: simulated cards only (refused likewise)
