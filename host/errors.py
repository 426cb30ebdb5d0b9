"""Errors a user can cause. The CLI prints their message in one line and exits non-zero."""


class PoloError(Exception):
    """A problem the user can fix; the message says what to do."""


class ArrayDefinitionError(PoloError):
    """An array definition file is missing, malformed or out of range."""


class CalibrationError(PoloError):
    """A calibration file is missing, corrupt, truncated or made for another array."""


class DeviceError(PoloError):
    """A radio, board or serial port is missing or does not answer as expected."""


class RecordingError(PoloError):
    """An IQ recording is missing, corrupt or truncated."""


class EstimationError(PoloError):
    """Input to an estimator is unusable (NaNs, too few elements for the smoothing, out of model range)."""
