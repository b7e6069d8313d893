"""Ego policies evaluated in tae-stress environments."""
