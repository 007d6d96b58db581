"""Benchmarks and the tables of ``docs/``: each module runs as a script
(``python benchmarks/<name>.py``) and imports as ``benchmarks.<name>`` (tests)."""
