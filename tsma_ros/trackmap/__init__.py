"""The track map: many passes fused by chainage, and the change over time (issue 16)."""
