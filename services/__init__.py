"""Trepang services: one package per capability (see each package's SERVICE spec)."""
