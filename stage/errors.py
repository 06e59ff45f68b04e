"""Hardware exceptions. Each carries what the device said, so a scan file can record it."""
from __future__ import annotations

#: GRBL 1.1 error codes (gnea/grbl doc/csv/error_codes_en_US.csv), abbreviated.
GRBL_ERRORS = {
    1: "expected command letter: a G-code word has no letter",
    2: "bad number format: a G-code word value is missing or malformed",
    3: "invalid statement: '$' system command not recognized or supported",
    4: "value < 0: negative value for an expected positive value",
    5: "setting disabled: homing is not enabled via settings ($22)",
    6: "value < 3 usec: minimum step pulse time must be greater than 3 usec",
    7: "EEPROM read fail: restoring affected settings to defaults",
    8: "not idle: '$' command cannot be used unless Grbl is idle",
    9: "G-code lock: G-code is locked out during alarm or jog state",
    10: "homing not enabled: soft limits cannot be enabled without homing",
    11: "line overflow: max characters per line exceeded, line not executed",
    12: "step rate > 30 kHz: a '$' setting would exceed the maximum step rate",
    13: "check door: safety door detected as opened",
    14: "line length exceeded: build info or startup line too long for EEPROM",
    15: "travel exceeded: jog target exceeds machine travel, jog ignored",
    16: "invalid jog command: no '=' or prohibited g-code in jog",
    17: "setting disabled: laser mode requires PWM output",
    20: "unsupported command: unsupported or invalid g-code command in block",
    21: "modal group violation: more than one g-code command from the same modal group",
    22: "undefined feed rate: feed rate has not yet been set or is undefined",
    23: "g-code command in block requires an integer value",
    24: "more than one g-code command that requires axis words in block",
    25: "repeated g-code word found in block",
    26: "no axis words found in block for a command that requires them",
    27: "line number value is invalid",
    28: "g-code command is missing a required value word",
    29: "G59.x work coordinate systems are not supported",
    30: "G53 only allowed with G0 and G1 motion modes",
    31: "axis words found in block when no command or modal state uses them",
    32: "G2 and G3 arcs require at least one in-plane axis word",
    33: "motion command target is invalid",
    34: "arc radius value is invalid",
    35: "G2 and G3 arcs require at least one in-plane offset word",
    36: "unused value words found in block",
    37: "G43.1 dynamic tool length offset is not assigned to the tool length axis",
    38: "tool number greater than max supported value",
}

#: GRBL 1.1 alarm codes (gnea/grbl doc/csv/alarm_codes_en_US.csv), abbreviated.
GRBL_ALARMS = {
    1: "hard limit triggered; machine position likely lost, re-homing recommended",
    2: "soft limit: motion target exceeds machine travel; position retained, safe to unlock",
    3: "abort during cycle: reset while in motion; position likely lost, re-homing recommended",
    4: "probe fail: probe not in the expected initial state",
    5: "probe fail: probe did not contact the workpiece within travel",
    6: "homing fail: the active homing cycle was reset",
    7: "homing fail: safety door was opened during homing",
    8: "homing fail: pull-off travel failed to clear the limit switch",
    9: "homing fail: could not find the limit switch within search distance",
}


class HardwareError(Exception):
    """Any stage or load-cell fault. ``str(exc)`` is one line fit for a scan file."""


class StageError(HardwareError):
    """A stage fault."""


class GrblError(StageError):
    """GRBL answered ``error:N`` to a line."""

    def __init__(self, code: int, command: str):
        self.code, self.command = code, command
        meaning = GRBL_ERRORS.get(code, "unknown error code")
        super().__init__(f"GRBL error:{code} ({meaning}) in reply to {command!r}")


class StageAlarm(StageError):
    """The controller is in alarm (``ALARM:N``); N is GRBL's alarm code."""

    def __init__(self, code: int, detail: str = ""):
        self.code = code
        meaning = GRBL_ALARMS.get(code, "unknown alarm code")
        super().__init__(f"stage ALARM:{code} ({meaning}){'; ' + detail if detail else ''}")


class StageTimeout(StageError):
    """No answer in time."""


class StageDisconnected(StageError):
    """The port vanished or the device stopped answering at the transport level."""


class LimitError(StageError, ValueError):
    """A target outside the soft limits; refused before anything is sent."""


class LoadCellError(HardwareError):
    """A load-cell fault: bad reply, timeout, disconnect."""
