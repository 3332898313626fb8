"""fabplace: probabilistic visual place recognition and loop closure (FAB-MAP)."""
import logging
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("fabplace")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = ["__version__"]
