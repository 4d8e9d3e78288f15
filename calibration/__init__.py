"""tiwm.calibration: int8 calibration data and accuracy measurement."""
