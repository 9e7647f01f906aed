"""Environments with expert demonstrations (the task side: data sources and their metrics)."""
