"""The inference layer: the parameters θ, priors, proposals, the one likelihood (and its exact gradient),
the hand-written Metropolis-Hastings sampler with checkpoints and run files, the PyMC model and runs,
the grid posterior, the mode-bin pick and simulation-based calibration.

Imports the physics layer, never the design, report, workflow or command layers.
"""
