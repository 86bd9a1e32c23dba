"""lrnav-geo: overhead imagery to long-range navigation cost maps and routes.

The library logs through :mod:`logging` and never prints; the ``lrnav-geo`` CLI renders progress.
"""
import logging

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())
