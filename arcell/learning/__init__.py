"""Learning: detector, orientation classifier and position regressor (torch)."""
