"""tiwm.sim: the synthetic world, training sequences, tiwm-scenes and tiwm-record."""
