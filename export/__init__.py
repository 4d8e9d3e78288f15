"""tiwm.export: builds bundles (torch, ONNX tracing, quantization). Never imported by the runtime."""
