"""Named errors of drs-scan. Every module raises one of these, never a bare Exception."""


class DrsError(Exception):
    """Base class of every error raised by drs-scan code."""


class ConfigError(DrsError):
    """A configuration file or override is invalid (unknown field, wrong type, bad value)."""


class DecodeError(DrsError):
    """A payload could not be decoded into a known message (not msgpack, unknown schema, bad field)."""


class EncodeError(DrsError):
    """A message could not be encoded (unknown type, value msgpack cannot carry)."""


class BusError(DrsError):
    """The message bus failed (session could not open, query timed out, no reply)."""


class QueryError(BusError):
    """A queryable answered with an error, or did not answer in time."""


class ValidationError(DrsError):
    """A decoded message is well-formed but its content is not acceptable (NaN, out of range, ...)."""


class SafetyError(DrsError):
    """A safety condition prevents an action (e-stop latched, protective stop, missing liveliness)."""


class SimulationError(DrsError):
    """The MuJoCo digital twin reported a physics warning or an impossible request."""


class CalibrationError(DrsError):
    """A spectrometer reference is missing, saturated or inconsistent."""
