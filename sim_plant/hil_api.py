"""Which HIL API a driver talks to: Quanser's `quanser.hardware` or the emulator.

    hil = load_hil("quanser")    # the real arm; HilApiUnavailable if Quanser's API is missing
    hil = load_hil("emulator")   # sim_plant.hil_emulator
    card = hil.HIL(); ...; hil.enumerations.BufferOverflowMode.OVERWRITE_ON_OVERFLOW

Both modules then offer HIL, HILError, Clock, MAX_STRING_LENGTH and the `enumerations`
submodule (Quanser exports BufferOverflowMode only from quanser.hardware.enumerations, so a
driver takes it from there for both).
"""

from __future__ import annotations

import importlib

HIL_CHOICES = ("quanser", "emulator")


class HilApiUnavailable(ImportError):
    """Quanser's Python API is not installed; the message is one line for the user."""


def load_hil(name: str):
    """The HIL module `name` (one of HIL_CHOICES), its `enumerations` submodule imported."""
    if name == "emulator":
        return importlib.import_module("sim_plant.hil_emulator")
    if name != "quanser":
        raise ValueError(f"hil = {name!r}; allowed: {', '.join(HIL_CHOICES)}")
    try:
        module = importlib.import_module("quanser.hardware")
        importlib.import_module("quanser.hardware.enumerations")
    except (ImportError, OSError) as error:  # OSError: installed, but its QUARC runtime library does not load
        raise HilApiUnavailable(
            f"Quanser's Python API (quanser.hardware, from the Quanser SDK) cannot be imported ({error}); install "
            "it for the real QArm, or run on the emulator with -p hil:=emulator") from None
    return module
