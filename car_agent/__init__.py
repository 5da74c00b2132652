"""drivelab car agent: runs on the car or as the simulated car; needs no torch, fastapi or rerun."""

__version__ = "0.1.0"
