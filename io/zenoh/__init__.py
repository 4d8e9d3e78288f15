"""tiwm.io.zenoh: sessions and keys, the bounded subscriber, the map queryable, plan and status messages,
tiwm-router."""
