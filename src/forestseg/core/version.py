"""The one version string: the package metadata's (pyproject.toml)."""
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("forestseg")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"
