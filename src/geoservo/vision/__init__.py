"""Feature detection in depth images (the classical baselines' features)."""
