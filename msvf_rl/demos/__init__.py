"""Demonstrations: scripted demonstrators, recording, the on-disk format, MCAP import."""

from .data import (DEMO_FORMAT, DemoError, check_noise, demos_from_mcap, load_demo_option, load_demos, record_demos,
                   save_demos)
from .demonstrator import DEMONSTRATORS, DemoGeometry, ScriptedInsertion, demonstrator_for

__all__ = [
    "DEMO_FORMAT", "DEMONSTRATORS", "DemoError", "DemoGeometry", "ScriptedInsertion", "check_noise",
    "demonstrator_for", "demos_from_mcap", "load_demo_option", "load_demos", "record_demos", "save_demos",
]
