"""Timing and A/B tools: the GPU check, the release side by side and end to end."""
