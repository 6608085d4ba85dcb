"""cdr-rt: a real-time controller service for cable-driven robots."""

__version__ = "0.1.0"
