"""Wasser sim package."""
