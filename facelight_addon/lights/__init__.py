"""Near-field light calibration from the mirror sphere and the face: the `calibrate` command."""
