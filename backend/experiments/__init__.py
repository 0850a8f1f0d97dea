"""The paper's experiments in simulation: conditions, presets, the runner and its results."""
