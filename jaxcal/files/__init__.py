"""Files: reading positions and recordings, writing CSV and the calibration JSON."""
