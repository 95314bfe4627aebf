"""Base error of the package; each module derives its own (``BagError``, ``CalibrationError`` ...)."""


class WingInspectionError(Exception):
    """An error whose message tells the user what was expected and what to do."""
