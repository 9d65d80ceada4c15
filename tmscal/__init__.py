"""tmscal: a workbench for thermal-management-system identification and calibration."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("tmscal")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
