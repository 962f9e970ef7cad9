"""crowdflow: learn, predict and simulate extremely dense crowds from video with CrowdMPM."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("crowdflow")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
