"""sortcal: perception."""
