"""Slow, obviously-correct reference implementations for the tests."""
