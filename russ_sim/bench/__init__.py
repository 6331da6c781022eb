"""Experiments and timings: contact scenarios now; paper sweeps and reports later."""
