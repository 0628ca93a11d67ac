"""Geometry helpers: rigid transforms (numpy) and pinhole projection."""
