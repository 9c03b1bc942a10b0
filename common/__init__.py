"""Shared layer of drs-scan: wire schemas, codec, key expressions, bus, clock, config.

It holds no service logic. Every service imports from here and from nowhere else in the
project's shared code.
"""
