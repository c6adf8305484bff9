"""Pick scheduling over a short horizon (in progress; see runtime.targeting for the default
most-urgent-first order)."""
