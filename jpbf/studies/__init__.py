"""Studies over many runs: batched parameter sweeps and validation against experiments
(`sweep`)."""
