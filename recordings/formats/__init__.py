"""Recording formats: open and stream any supported recording, write recordings, find topics, decode depth."""
