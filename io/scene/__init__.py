"""tiwm.io.scene: the scene schema (the runtime's input on the wire) and the rasterizer."""
