"""kinegait: a declarative dataflow framework for marker-based Kinect gait analysis.

The core (this package) knows pipelines, plugins, stores and schedulers; the algorithms are
plugins under ``kinegait.stages`` (the repository's ``stages/`` folder) or in other packages.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("kinegait")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
