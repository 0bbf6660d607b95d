"""The evaluation's studies that are modules of their own (the older ones are in evaluation.py)."""
