"""tiwm.bench: the latency benchmark suite (tiwm-bench)."""
