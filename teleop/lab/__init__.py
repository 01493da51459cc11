"""The lab: experiment sweeps, their cells and metrics, reports and figures. Only the command
line imports it; the core never does."""
