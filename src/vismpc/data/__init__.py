"""Datasets: the zarr episode store and autonomous random data collection."""
