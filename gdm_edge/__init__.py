"""gdm-edge: gas-distribution mapping policies (GDM-Net) for small drones.

This package is the vehicle runtime and the home of every shared concept.
It imports numpy, onnxruntime, pymavlink and the standard library only —
never torch (DESIGN.md).
"""

__version__ = "0.1.0"
