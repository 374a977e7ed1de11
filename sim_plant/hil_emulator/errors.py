"""`HILError` and the Quanser error codes the emulator raises.

Quanser's `HILError(error_code)` (quanser.hardware.exceptions, derived from
quanser.common.GenericError) keeps the negative code in `error_code` and gives its text through
`get_error_message()`, which asks the QUARC runtime for the message of that code. The emulator's
`HILError` has the same constructor, attribute and method; its message is the text of Quanser's
enum comment for the code, followed by what the emulator refused, e.g.

    "One of the other input channels that was specified is not a valid channel number. [...]
     (emulator: read: other input channel 2000 is not in the qarm_usb map)"

Code numbers: the position of the name in `enum tag_error` of a public copy of Quanser's
quanser_errors.h (counted; QERR_INVALID_ARGUMENT = 4 and QERR_WOULD_BLOCK = 34 agree with the
literals in Quanser's own Python code, quanser/devices/interfaces.py). A driver should compare
with these names, never with literals. Which code the real qarm_usb gives for an unplugged cable
and for a task read before task_start is not documented: the emulator's choices are noted where
they are raised (sim_plant/hil_emulator/hil.py).
"""

from __future__ import annotations

# name: (code, Quanser's text, shortened where it runs long)
_CODES = {
    "QERR_INVALID_ARGUMENT": (4, "One of the arguments is invalid."),
    "QERR_NOT_SUPPORTED": (6, "The specified option or operation is not supported."),
    "QERR_INVALID_CARD_HANDLE": (88, "The given t_card handle is not a valid card."),
    "QERR_MISSING_ANALOG_INPUTS": (95, "No analog input channels were specified even though the number of "
                                       "analog inputs is nonzero."),
    "QERR_MISSING_ENCODER_INPUTS": (97, "No encoder input channels were specified even though the number of "
                                        "encoder inputs is nonzero."),
    "QERR_MISSING_DIGITAL_INPUTS": (99, "No digital input channels were specified even though the number of "
                                        "digital inputs is nonzero."),
    "QERR_MISSING_OTHER_INPUTS": (101, "No other input channels were specified even though the number of other "
                                       "inputs is nonzero."),
    "QERR_MISSING_ANALOG_OUTPUTS": (96, "No analog output channels were specified even though the number of "
                                        "analog outputs is nonzero."),
    "QERR_MISSING_PWM_OUTPUTS": (98, "No PWM output channels were specified even though the number of PWM "
                                     "outputs is nonzero."),
    "QERR_MISSING_DIGITAL_OUTPUTS": (100, "No digital outputs were specified even though the number of digital "
                                          "outputs is nonzero."),
    "QERR_MISSING_OTHER_OUTPUTS": (102, "No other output channels were specified even though the number of other "
                                        "outputs is nonzero."),
    "QERR_INVALID_TASK_HANDLE": (105, "An invalid task handle was passed as an argument to a HIL function."),
    "QERR_BOARD_NOT_FOUND": (108, "An operating system specific kernel-level driver for the specified card "
                                  "could not be found. The card or driver may not be installed."),
    "QERR_BUFFER_OVERFLOW": (111, "For a read operation, the buffer has overflowed. [...] For HIL Timebase "
                                  "blocks or HIL tasks, oversampling has occurred."),
    "QERR_INVALID_ANALOG_INPUT_CHANNEL": (121, "One of the analog input channels that was specified is not a "
                                               "valid channel number."),
    "QERR_INVALID_ENCODER_INPUT_CHANNEL": (124, "One of the encoder input channels that was specified is not a "
                                                "valid channel number."),
    "QERR_INVALID_DIGITAL_INPUT_CHANNEL": (127, "One of the digital input channels that was specified is not a "
                                                "valid channel number."),
    "QERR_INVALID_OTHER_INPUT_CHANNEL": (130, "One of the other input channels that was specified is not a valid "
                                              "channel number. Refer to the documentation for your card."),
    "QERR_INVALID_ANALOG_OUTPUT_CHANNEL": (133, "One of the analog output channels that was specified is not a "
                                                "valid channel number."),
    "QERR_INVALID_PWM_OUTPUT_CHANNEL": (136, "One of the PWM output channels that was specified is not a valid "
                                             "channel number."),
    "QERR_INVALID_DIGITAL_OUTPUT_CHANNEL": (139, "One of the digital output channels that was specified is not a "
                                                 "valid channel number."),
    "QERR_INVALID_OTHER_OUTPUT_CHANNEL": (142, "One of the other output channels that was specified is not a "
                                               "valid channel number. Refer to the documentation for your card."),
    "QERR_CLOCK_NOT_SUPPORTED": (144, "The specified clock is not supported by the board-specific HIL driver for "
                                      "this board."),
    "QERR_HARDWARE_CLOCK_IN_USE": (145, "The specified hardware clock is already in use for another operation and "
                                        "the board-specific HIL driver for this board does not permit sharing of the "
                                        "hardware clock."),
    "QERR_CLOCK_FREQUENCY_NOT_POSITIVE": (149, "The clock frequency specified is negative or zero. The clock "
                                               "frequency must be positive."),
    "QERR_CLOCK_FREQUENCY_TOO_HIGH": (150, "The clock frequency is too high for the specified clock."),
    "QERR_CLOCK_FREQUENCY_TOO_LOW": (151, "The clock frequency is too low for the specified clock."),
    "QERR_INVALID_OPERATION_HANDLE": (156, "An invalid operation handle was passed as an argument to the "
                                           "board-specific HIL driver."),
    "QERR_TOO_MANY_SAMPLES_FOR_BUFFER": (159, "The number of samples requested in the read or write operation is "
                                              "more than the number of samples being buffered by the task."),
    "QERR_MISSING_ANALOG_INPUT_BUFFER": (160, "Analog input channels have been specified but not enough buffer "
                                              "space has been provided for the read operation."),
    "QERR_MISSING_ENCODER_INPUT_BUFFER": (161, "Encoder input channels have been specified but not enough buffer "
                                               "space has been provided for the read operation."),
    "QERR_MISSING_DIGITAL_INPUT_BUFFER": (162, "Digital input channels have been specified but not enough buffer "
                                               "space has been provided for the read operation."),
    "QERR_MISSING_OTHER_INPUT_BUFFER": (163, "Other input channels have been specified but not enough buffer "
                                             "space has been provided for the read operation."),
    "QERR_MISSING_ANALOG_OUTPUT_BUFFER": (164, "Analog output channels have been specified but not enough values "
                                               "have been provided for the write operation."),
    "QERR_MISSING_PWM_OUTPUT_BUFFER": (165, "PWM output channels have been specified but not enough values have "
                                            "been provided for the write operation."),
    "QERR_MISSING_DIGITAL_OUTPUT_BUFFER": (166, "Digital output channels have been specified but not enough values "
                                                "have been provided for the write operation."),
    "QERR_MISSING_OTHER_OUTPUT_BUFFER": (167, "Other output channels have been specified but not enough values have "
                                              "been provided for the write operation."),
    "QERR_UNRECOGNIZED_BOARD_TYPE": (179, "The specified board type is not recognized. Please install the "
                                          "board-specific HIL driver for this board type."),
}

# The codes as module constants, Quanser's sign: negative (QERR_X here is -code).
for _name, (_code, _text) in _CODES.items():
    globals()[_name] = -_code
MESSAGES = {-code: text for code, text in _CODES.values()}
del _name, _code, _text


class HILError(Exception):
    """A HIL call failed: `error_code` is Quanser's negative code; `get_error_message()` its text
    (with the emulator's reason after it). Same constructor and method as Quanser's HILError."""

    def __init__(self, error_code: int, detail: str = "") -> None:
        super().__init__(error_code)
        self.error_code = error_code
        self.detail = detail

    def get_error_message(self, locale=None, buffer_size=-1) -> str:
        text = MESSAGES.get(self.error_code, f"Unknown error {self.error_code}.")
        return f"{text} (emulator: {self.detail})" if self.detail else text

    def __str__(self) -> str:
        return f"HILError {self.error_code}: {self.get_error_message()}"
