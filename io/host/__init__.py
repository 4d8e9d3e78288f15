"""tiwm.io.host: the host process: signals, thread names and scheduling, progress output, network namespaces."""
