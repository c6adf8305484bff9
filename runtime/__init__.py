"""sortcal: runtime."""
