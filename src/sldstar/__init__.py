"""sldstar: camera localization by scene landmark detection (SLD*, Do & Sinha, 3DV 2024)."""

__version__ = "0.1.0"
