"""The one error type of the calibration pipeline."""


class CalibrationError(Exception):
    """A log or an option that cannot be calibrated from; the message says what is wrong and what to do."""
