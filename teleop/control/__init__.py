"""Controllers as pure step functions: numpy in, torque and new state out; no I/O, no clock."""

from teleop.control.base import Controller, make_controller

__all__ = ["Controller", "make_controller"]
