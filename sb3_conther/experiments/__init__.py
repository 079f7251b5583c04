"""Experiments: studies (a declared grid of runs on a SQL queue), comparisons, and their reports."""
