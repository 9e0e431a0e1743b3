"""Wasser agent package."""
