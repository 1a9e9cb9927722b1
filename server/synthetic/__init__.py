"""Synthetic data for tests, benchmarks and demos: framesets, recorded sessions, datasets, trained runs.

Nothing in the product's data path imports this package; it makes realistic inputs (real JPEG
and PNG sizes, real MCAP files through the real recorder, real exports) without a robot.
"""
