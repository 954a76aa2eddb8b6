"""Robot-Relay: building-wide, calibration-free visual servoing from fixed cameras."""

__version__ = "0.1.0"
