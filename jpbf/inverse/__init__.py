"""Inverse problems: observation operators (`observe`), losses on trajectories (`losses`),
fitting parameters to observations (`identify`, `fit`)."""
