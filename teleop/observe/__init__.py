"""The observation room: telemetry rows, their collection from both sites, the run summary."""
