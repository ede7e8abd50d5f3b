"""volrecon benchmarks (not shipped): ``python3.11 dev.py bench``."""
