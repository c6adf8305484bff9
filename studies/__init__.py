"""sortcal: studies."""
