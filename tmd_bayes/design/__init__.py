"""The design layer: classical and optimised damper designs (Den Hartog, Warburton, H2, J-optimum, MAP).

Imports physics and inference.
"""
