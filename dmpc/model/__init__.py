"""The shared building model: the thermal network (``physics``) and the door exchange fit (``door``).

Both the agents (their OCPs) and the plant (its simulator) import it from here, so neither side
imports the other's package for it.
"""
