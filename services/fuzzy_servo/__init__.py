"""Fuzzy servo: the learning interval type-2 fuzzy visual servo of paper 002, section IV."""
