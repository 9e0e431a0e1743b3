"""Wasser eval package."""
