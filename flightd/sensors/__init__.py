"""Sensor ingest: camera and ToF backends behind one interface (opencv, sim, replay)."""
