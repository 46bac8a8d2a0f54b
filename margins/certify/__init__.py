"""Certifying one plan the tool did not make: a plan mask (verify) or a straight drill path and the
search for the safest one (trajectory). May import every layer below and margins.service."""
