"""bevkit: benchmark Bird's-Eye-View view transforms behind one plugin interface."""

__version__ = "0.1.0"
