"""Evaluation harnesses: commands that score a service's algorithm on the in-process
simulator (and, where asked, the detector), outside the running stack.

A harness may import several services' plain modules, which a service may not: it is
the test bench, not part of the vehicle's dataflow. No service and nothing in
``shared/`` imports from here; ``shared/cli.py`` registers the commands.
"""
