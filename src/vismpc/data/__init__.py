"""Datasets: the zarr episode store, random data collection and aggregation, and the views every
method shares (`windows`: the one held-out episode rule, resizing, sequence windows; `frame_pairs`;
`correspondence`). Nothing here imports a method."""
