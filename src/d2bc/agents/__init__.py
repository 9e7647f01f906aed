"""Trained policies behind other frameworks' agent interfaces (the CARLA Leaderboard)."""
