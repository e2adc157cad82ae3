"""On the robot: the guarded online step (``guard``), ``OnlineController`` (``online``), the
middleware-independent loop (``loop``) and the replay of recorded bags (``replay``)."""
