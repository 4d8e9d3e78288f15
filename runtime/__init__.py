"""tiwm.runtime: serves bundles on the vehicle. Never imports torch; nothing imports it."""
