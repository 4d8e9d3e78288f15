"""The synthetic world: an all-way-stop town whose scenes train, calibrate, benchmark and drive TIWM."""
