"""Shared package of the DIDI teleoperation testbed: control laws, certificate, wire, sites."""

__version__ = "0.1.0"
