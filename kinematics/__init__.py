"""sortcal: kinematics."""
