"""fts-guidance: the per-vehicle service (MAVLink in and out, neighbours over Zenoh)."""
