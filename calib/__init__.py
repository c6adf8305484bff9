"""sortcal calibration: sessions, the paper's methods, the joint least-squares fit."""
__version__ = "0.1.0"
