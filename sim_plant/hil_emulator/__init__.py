"""An emulator of Quanser's HIL API (`quanser.hardware`) for the QArm's board "qarm_usb", on the
simulated plants of sim_plant (pure Python + numpy; MuJoCo for the 4-DOF backing). No ROS.

Code written against Quanser's module works unchanged with this one in its place:

    hil = sim_plant.hil_api.load_hil("emulator")      # or "quanser"
    card = hil.HIL(); card.open("qarm_usb", "0")
    ... hil.HILError, hil.Clock.HARDWARE_CLOCK_0, hil.MAX_STRING_LENGTH,
    ... hil.enumerations.BufferOverflowMode.OVERWRITE_ON_OVERFLOW

Configure a board before opening it with `register_board(identifier, BoardSettings(...))`
(settings.py); inject faults through `card.board` (board.py) or the settings' schedule. What is
modelled and what is not: doc/hil.md.
"""

from sim_plant.hil_emulator import enumerations
from sim_plant.hil_emulator.enumerations import BufferOverflowMode, Clock
from sim_plant.hil_emulator.errors import HILError
from sim_plant.hil_emulator.hil import HIL
from sim_plant.hil_emulator.settings import BoardSettings, Fault, forget_boards, get_board, parse_fault, register_board

# Quanser's quanser.hardware.MAX_STRING_LENGTH (quanser/hardware/types.py): "the string is
# null-terminated", for set_card_specific_options' size.
MAX_STRING_LENGTH = 2147483647

__all__ = ["HIL", "HILError", "Clock", "MAX_STRING_LENGTH", "enumerations", "BufferOverflowMode", "BoardSettings",
           "Fault", "parse_fault", "register_board", "get_board", "forget_boards"]
