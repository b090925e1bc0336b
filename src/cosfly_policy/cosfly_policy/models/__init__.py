"""Learned models of cosfly_policy (each in its own lerobot-style subpackage)."""
