"""The Rerun room: the viewer process, the recording writer and the reader of recordings.

- ``sdk``: the Rerun SDK itself, loaded with its allocator's settings (every module here uses
  it through this one)
- ``entities``: the entity paths and timelines (what loggers and dashboards agree on)
- ``viewer``: the ``rerun`` binary, a web viewer served on loopback, merging per-process files
- ``writer``: ``Recorder`` (one process's recording) and ``AsyncRecorder`` (off the loop),
  drawing through ``columns`` (column writes, events), ``series`` (a site's and both sites'
  time series), ``network`` (the middleman's records) and ``world`` (the robots in 3D)
- ``reader``: ``read_recording`` and ``summarize_recording`` (over ``rrd``, the file access)
- ``stored``: what a new run takes from an old recording (its scenario, its operator's torque)

The dashboards (blueprints) are not imported here: the command line hands one to ``Recorder``.
"""
