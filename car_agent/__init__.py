"""drivelab car agent: runs on the car (or as the simulated car). Light: numpy, opencv, pydantic, websockets, onnxruntime."""

__version__ = "0.1.0"
