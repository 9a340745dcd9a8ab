"""Flight recorder: every bus message to MCAP (Foxglove JSON schemas), MAVLink traffic to .tlog."""
