"""mfp: fast map-free trajectory prediction."""

__version__ = "0.1.0"
