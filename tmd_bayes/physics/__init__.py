"""The physics layer: ground-motion records, the shear building and its damper, RK4 and the exact
discretization, the fast modal path and its compiled kernels, the two-mass system of Eq. 1.

Imports nothing above it (only :mod:`tmd_bayes.errors`).
"""
