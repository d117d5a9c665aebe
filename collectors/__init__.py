"""Scripted and policy rollouts."""
