"""One subject end to end: the run folder, the stage cache, run/update, biometrics and the report."""
