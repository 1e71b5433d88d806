"""Controller apps: bind a law to a rig, run an experiment, write its outputs."""
