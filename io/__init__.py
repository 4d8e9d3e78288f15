"""tiwm.io: the wire and raster contracts (spec, scene schema, rasterizer, bundles, CAN protocol)."""
