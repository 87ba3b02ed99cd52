"""Event data: DSEC reader, ground-truth codecs, synthetic DSEC-format scenes, loader."""
