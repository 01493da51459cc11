"""Controllers as pure step functions on lists of floats; no I/O, no clock."""

from teleop.control.base import Controller, make_controller

__all__ = ["Controller", "make_controller"]
