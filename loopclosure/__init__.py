"""loopclosure."""
