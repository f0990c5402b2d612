"""Example user targets (used by the tests)."""
