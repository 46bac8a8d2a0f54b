"""Characterising a system before planning: scanner fidelity, target registration error and the
error of each budget source at a structure. May import core, io, case and engine."""
