"""The ``teleop`` command line: one module per command. Nothing outside this package and the lab
imports it; the processes parse their flags with ``teleop.flags``."""
