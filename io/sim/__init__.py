"""tiwm.io.sim: the synthetic world, training sequences, recordings, tiwm-scenes and tiwm-record."""
