"""The version of forcediff (``forcediff.__version__``), recorded in every checkpoint and export."""

__version__ = "0.1.0"
