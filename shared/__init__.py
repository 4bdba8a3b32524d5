"""Trepang shared library: schemas, topics, bus, service runtime, settings, logging."""
