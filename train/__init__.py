"""tiwm.train: training (tiwm-train), evaluation (tiwm-eval) and attention views (tiwm-viz)."""
