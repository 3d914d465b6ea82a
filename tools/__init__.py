"""Ground-station tools."""
