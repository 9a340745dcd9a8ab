"""flightd: companion-computer software for vision-guided aerial manipulation."""

__version__ = "0.1.0"
