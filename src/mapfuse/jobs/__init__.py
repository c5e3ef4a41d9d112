"""The jobs a command runs, one library call each (geo-referencing, anchoring, the rig pipeline)."""
