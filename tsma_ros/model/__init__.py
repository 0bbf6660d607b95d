"""Vehicle, rail and the coupled vehicle-track simulation (Section 2 of the paper)."""
