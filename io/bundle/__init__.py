"""tiwm.io.bundle: model bundles: the manifest, the model's I/O spec, Ed25519 signatures."""
