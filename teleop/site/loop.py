"""(The single-process loop that was here, ``run_single``, is now the in-process engine,
``teleop.lab.inproc``: the same run as the three processes, in one process.)"""
