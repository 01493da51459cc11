"""The lab: experiment sweeps, their cells and metrics, reports and figures. Only the command
line (``teleop sweep``, ``teleop report``) and ``experiments/`` import it; the core never does.

    spec.py      the sweep SPEC (TOML), validated by a pydantic model, resolved
    dotted.py    dotted scenario keys on plain dicts, the TOML writer
    cells.py     the SPEC expanded into validated scenarios, each keyed by its hash
    runner.py    one cell = one ``teleop run`` process; local or Dask executors; run_sweep
    metrics.py   metrics and a down-sampled series from a cell's recording
    results.py   the results folder (written per cell, a table of rows) and its reader
    labels.py    column names with units, value formatting
    plotting.py  what every figure shares (matplotlib Agg, colours, saving)
    figures.py   the figure kinds drawn from the time series, and the registry of kinds
    charts.py    the figure kinds drawn from the table's columns
    report.py    report.md: the markdown table and the figures
"""
