"""Mission logic: state machine, mission spec, metrics. Pure, no I/O."""
