"""fesexo: hybrid FES + exoskeleton elbow experiments, from calibration to report."""

__version__ = "0.1.0"
