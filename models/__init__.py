"""Model training, shipped ONNX models and the synthesised talking-head corpus."""
