"""Benchmarks of the margin pipeline (not tests): ``python -m benchmarks`` or ``python benchmarks/run.py``.

See benchmarks/README.md for what is measured and the figures of the reference machine.
"""
