"""Closed-loop evaluation: batched rollouts, checkpoint sweeps, selection, route diversity."""
