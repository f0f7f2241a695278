"""FreeCap core: pure algorithms and data types for calibration-free LiDAR + camera motion capture.

This package depends only on numpy, scipy, opencv and onnxruntime. It never imports
the message bus (zenoh) or the web stack (fastapi, uvicorn): every algorithm here is
usable from a notebook. Conventions (units, frames, rotation direction) are in
``docs/conventions.md``.
"""

__version__ = "0.1.0"
