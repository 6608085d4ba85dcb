"""The CiA 402 power state machine as data: states, statusword decoding, controlword commands,
and one transition table that both the driver (which controlword leads where) and the simulated
drive (where a controlword leads) read, as canopen's profiles/p402.py does.

States and masks: CiA 402 (IEC 61800-7-201) section 6.4 / docs/can_protocols.md. Commands are
decoded from controlword bits 0-3 and 7 (switch on, enable voltage, quick stop (active low),
enable operation, fault reset); a fault reset is the rising edge of bit 7.
"""

from __future__ import annotations

NOT_READY = "NOT READY TO SWITCH ON"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
FAULT = "FAULT"
UNKNOWN = "UNKNOWN"

# (mask, value) -> state, from CiA 402 (docs/can_protocols.md)
SW_STATES = (
    (0x4F, 0x00, NOT_READY),
    (0x4F, 0x40, SWITCH_ON_DISABLED),
    (0x6F, 0x21, READY),
    (0x6F, 0x23, SWITCHED_ON),
    (0x6F, 0x27, OPERATION_ENABLED),
    (0x6F, 0x07, QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, FAULT),
)
FAULT_STATES = (FAULT, FAULT_REACTION_ACTIVE)

# Controlword commands (the value a master sends; CiA 402 table 5)
SHUTDOWN, SWITCH_ON, ENABLE_OPERATION, DISABLE_VOLTAGE, QUICK_STOP, DISABLE_OPERATION, FAULT_RESET = \
    "shutdown", "switch on", "enable operation", "disable voltage", "quick stop", "disable operation", "fault reset"
COMMAND_WORDS = {SHUTDOWN: 0x06, SWITCH_ON: 0x07, ENABLE_OPERATION: 0x0F, DISABLE_VOLTAGE: 0x00,
                 QUICK_STOP: 0x02, DISABLE_OPERATION: 0x07, FAULT_RESET: 0x80}

# (state, command) -> (next state, CiA 402 transition number). Whatever is not here leaves the
# state unchanged. "switch on" and "disable operation" are the same word (0x07); the state tells
# them apart. "enable operation" from READY TO SWITCH ON runs transitions 3 and 4 in one step.
TRANSITIONS: dict[tuple[str, str], tuple[str, str]] = {
    (NOT_READY, "automatic"): (SWITCH_ON_DISABLED, "1"),
    (SWITCH_ON_DISABLED, SHUTDOWN): (READY, "2"),
    (READY, SWITCH_ON): (SWITCHED_ON, "3"),
    (READY, ENABLE_OPERATION): (OPERATION_ENABLED, "3+4"),
    (SWITCHED_ON, ENABLE_OPERATION): (OPERATION_ENABLED, "4"),
    (OPERATION_ENABLED, DISABLE_OPERATION): (SWITCHED_ON, "5"),
    (SWITCHED_ON, SHUTDOWN): (READY, "6"),
    (READY, DISABLE_VOLTAGE): (SWITCH_ON_DISABLED, "7"),
    (READY, QUICK_STOP): (SWITCH_ON_DISABLED, "7"),
    (OPERATION_ENABLED, SHUTDOWN): (READY, "8"),
    (OPERATION_ENABLED, DISABLE_VOLTAGE): (SWITCH_ON_DISABLED, "9"),
    (SWITCHED_ON, DISABLE_VOLTAGE): (SWITCH_ON_DISABLED, "10"),
    (SWITCHED_ON, QUICK_STOP): (SWITCH_ON_DISABLED, "10"),
    (OPERATION_ENABLED, QUICK_STOP): (QUICK_STOP_ACTIVE, "11"),
    (QUICK_STOP_ACTIVE, DISABLE_VOLTAGE): (SWITCH_ON_DISABLED, "12"),
    (FAULT_REACTION_ACTIVE, "automatic"): (FAULT, "14"),
    (FAULT, FAULT_RESET): (SWITCH_ON_DISABLED, "15"),
    (QUICK_STOP_ACTIVE, ENABLE_OPERATION): (OPERATION_ENABLED, "16"),
}
TORQUE_STATES = (OPERATION_ENABLED,)     # CST: only here does the drive produce torque


def _decode_state(statusword: int) -> str:
    for mask, value, name in SW_STATES:
        if statusword & mask == value:
            return name
    return UNKNOWN


_STATE_BITS = 0x6F                                     # every mask of SW_STATES is within these bits
assert all(mask & ~_STATE_BITS == 0 for mask, _, _ in SW_STATES)
_STATE_OF = tuple(_decode_state(bits) for bits in range(_STATE_BITS + 1))


def sw_state(statusword: int) -> str:
    """The state a statusword shows (SW_STATES, first match; UNKNOWN if none), by table: the driver
    decodes one per cycle and joint."""
    return _STATE_OF[statusword & _STATE_BITS]


def decode_command(controlword: int, previous: int = 0) -> str | None:
    """The command a controlword carries (CiA 402 table 5), or None (a reserved combination).

    Bit 7 wins: a rising edge is a fault reset, a held bit 7 is no command."""
    if controlword & 0x80:
        return FAULT_RESET if not previous & 0x80 else None
    if controlword & 0x02 == 0:
        return DISABLE_VOLTAGE
    if controlword & 0x04 == 0:
        return QUICK_STOP
    low = controlword & 0x0F
    if low == 0x06:
        return SHUTDOWN
    if low == 0x07:
        return SWITCH_ON          # = disable operation in OPERATION ENABLED
    if low == 0x0F:
        return ENABLE_OPERATION
    return None


def next_state(state: str, command: str | None) -> str:
    """Where `command` takes a drive in `state` (unchanged if the table has no such transition)."""
    if command is None:
        return state
    if state == OPERATION_ENABLED and command == SWITCH_ON:
        command = DISABLE_OPERATION
    return TRANSITIONS.get((state, command), (state, ""))[0]


def command_to(state: str, target: str) -> int:
    """The controlword that takes a drive from `state` to the adjacent `target` state (the
    driver's side of the same table); raises ValueError if the table has no such step."""
    for (src, cmd), (dst, _) in TRANSITIONS.items():
        if src == state and dst == target and cmd in COMMAND_WORDS:
            return COMMAND_WORDS[cmd]
    raise ValueError(f"CiA 402 has no transition from {state} to {target}")
