"""Model files shipped with FreeCap (the default LiDAR pose model, ONNX). Data only."""
