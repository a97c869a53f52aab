"""Files: the calibration file, recordings and result tables. Every writer is atomic."""
