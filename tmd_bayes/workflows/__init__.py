"""Workflows: the pipelines that combine the layers (the paper reproduction, the sampler comparison,
the benchmark). Commands call into these; nothing below imports them.
"""
